"""Placeholder of the ``experiment`` command: reproduces the paper (filled by issues 3 and 6)."""

import sys

USAGE = 'usage: experiment [--offline] [--output DIR]'


def main(argv=None):
    """
    Print the usage and that this command is not implemented yet.

    Parameters
    ----------
    argv : list of str, optional
        Command line arguments without the program name; ``None`` reads ``sys.argv``.

    Returns
    -------
    int
        Exit status 2: the command is not implemented yet.

    """
    argv = sys.argv[1:] if argv is None else argv
    issue = 3 if '--offline' in argv else 6
    print(USAGE, file=sys.stderr)
    print('experiment: not implemented yet: see issue %d' % issue, file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
