"""Placeholder of ``valve_sim``: CAN firmware emulator of the valve (filled by issue 4)."""

import sys

USAGE = 'usage: valve_sim [--interface IFACE] [--channel CH] [--node-id N] [--params FILE]'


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
    print('valve_sim: not implemented yet: see issue 4', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
