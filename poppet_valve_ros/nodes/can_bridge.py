"""Placeholder of ``can_bridge``: ROS 2 node bridging the valve CAN bus (issue 4)."""

import sys

USAGE = 'usage: can_bridge [--ros-args ...]'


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
    print('can_bridge: not implemented yet: see issue 4', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
