"""
Atomic file writes: a reader sees the old complete file or the new one, never a torn one.

Write to a temporary file in the same directory, fsync it, rename it over the target
(atomic on POSIX), then fsync the directory so the rename survives a power loss. Used for
learned tables and for experiment results.
"""

import os
import tempfile


def write_atomically(path, text):
    """
    Write ``text`` to ``path`` atomically (temporary file, fsync, rename, dir fsync).

    Parameters
    ----------
    path : str
        Target file; its directory must exist.
    text : str
        Content, written as UTF-8.

    Raises
    ------
    OSError
        When the file cannot be written; the previous file is then left untouched and no
        temporary file remains.

    """
    directory = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(dir=directory, prefix='.tmp-', suffix=suffix)
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
