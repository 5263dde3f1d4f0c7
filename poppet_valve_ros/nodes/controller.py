"""Placeholder of ``controller``: ROS 2 PID + feedforward controller node (filled by issue 5)."""

import sys

USAGE = 'usage: controller [--ros-args ...]'


def main(argv=None):
    """
    Print the usage and that this executable is not implemented yet.

    Parameters
    ----------
    argv : list of str, optional
        Command line arguments without the program name (unused).

    Returns
    -------
    int
        Exit status 2: the executable is not implemented yet.

    """
    print(USAGE, file=sys.stderr)
    print('controller: not implemented yet: see issue 5', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
