"""
Reliability, case 9 of doc/reliability.md: ``kill -9`` during learned-table saves, 100 times.

A child Python process saves tables with ``write_table_file`` (temporary file, fsync,
rename, fsync of the directory) in a tight loop, each save a new version, and reports each
completed save on its stdout. The test SIGKILLs it at a random moment (seeded) and then
loads the file with ``read_table_file``: it must parse, be one whole table (every value that
of one version) and be the last table saved, which is the last one the child reported or
the next one (the rename done, the report not yet written). The next child starts from the
version found. What SIGKILL cannot show: a power loss, which only the fsyncs guard against.
"""

import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
from poppet_valve_ros.controllers.table_file import read_table_file
from poppet_valve_ros.controllers.table_file import write_table_file
import pytest

#: Shared by the test and the child: the table of one version (7 pressures x 400 samples,
#: about 58 kB of YAML, saved in about 4 ms here). rows[0, 0] carries the version.
TABLE_SOURCE = '''
import numpy as np
from poppet_valve_ros.controllers.lookup_table import LookupTable

SHAPE = (7, 400)


def version_table(version):
    rows = np.sin(0.37 * version + 0.001 * np.arange(SHAPE[0] * SHAPE[1])).reshape(SHAPE)
    rows[0, 0] = version / 1000.0
    return LookupTable(LookupTable.zeros(n_samples=1).pressures_pa, rows, 16_000.0)


def version_of(table):
    return int(round(table.rows[0, 0] * 1000.0))
'''

#: The child: say ``ready`` once imported, wait for ``go <first version>``, then save
#: versions in a tight loop and report each completed save (``os.write``: unbuffered, one
#: line per save).
CHILD_SOURCE = TABLE_SOURCE + '''
import os
import sys

from poppet_valve_ros.controllers.table_file import write_table_file

path = sys.argv[1]
os.write(1, b'ready\\n')
version = int(sys.stdin.readline().split()[1])
while True:
    write_table_file(path, version_table(version))
    os.write(1, b'%d\\n' % version)
    version += 1
'''

#: Repetitions, and the longest random delay from ``go`` to SIGKILL [s].
REPETITIONS = 100
MAX_KILL_DELAY_S = 0.03

_shared = {}
exec(TABLE_SOURCE, _shared)  # noqa: S102 (the same source as the child's, on purpose)
version_table = _shared['version_table']
version_of = _shared['version_of']


def _spawn(path):
    return subprocess.Popen([sys.executable, '-c', CHILD_SOURCE, path],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


def _temp_files(directory):
    return sorted(name for name in os.listdir(directory) if name.startswith('.tmp-'))


@pytest.mark.slow
@pytest.mark.reliability
def test_kill_9_during_table_saves_leaves_the_last_good_table(tmp_path, reliability_figure):
    """
    SIGKILL a process saving tables 100 times: the file always loads the last table saved.

    Each repetition: ``go`` to a child that is ready (imported), a random delay within
    0..30 ms (seeded), then SIGKILL. The file must load and equal version_table(v) exactly,
    with v the last version the child reported (or the previous file's if none) or the one
    after it. Temporary files of interrupted saves are counted: they stay (``.tmp-*.yaml``
    beside the table, never read by ``read_table_file`` or ``--params-file``), one per save
    interrupted between the temporary file's creation and the rename.
    """
    rng = random.Random(9)
    path = str(tmp_path / 'learned.yaml')
    write_table_file(path, version_table(0))
    version = 0
    corrupt = []
    stale = []
    completed_saves = 0
    reported_next = 0          # kills between the rename and the report of a save
    no_save = 0                # kills before the child completed a save
    temps_before = 0
    interrupted = 0            # kills that left a temporary file (inside a save)
    start = time.monotonic()
    child = _spawn(path)
    try:
        for _ in range(REPETITIONS):
            delay = rng.uniform(0.0, MAX_KILL_DELAY_S)
            assert child.stdout.readline() == b'ready\n'
            child.stdin.write(b'go %d\n' % (version + 1))
            child.stdin.flush()
            time.sleep(delay)
            os.kill(child.pid, signal.SIGKILL)
            child.wait(10.0)
            out = child.stdout.read().split()
            child.stdout.close()
            child.stdin.close()
            child.stderr.close()
            assert child.returncode == -signal.SIGKILL, child.returncode
            reported = [int(v) for v in out]
            child = _spawn(path)       # the next one imports while this file is checked
            last = reported[-1] if reported else version
            completed_saves += len(reported)
            no_save += not reported
            try:
                table = read_table_file(path)
                found = version_of(table)
                expected = version_table(found)
                whole = (np.array_equal(table.rows, expected.rows)
                         and np.array_equal(table.pressures_pa, expected.pressures_pa)
                         and table.sample_rate_hz == expected.sample_rate_hz)
            except Exception as exc:   # any failure to load is a corrupt file
                corrupt.append(repr(exc))
                continue
            if not whole:
                corrupt.append('version %d torn' % found)
                continue
            if found not in (last, last + 1):
                stale.append((found, last))
            reported_next += found == last + 1
            temps = len(_temp_files(tmp_path))
            interrupted += temps > temps_before
            temps_before = temps
            version = found
    finally:
        child.kill()
        child.wait(10.0)
        for stream in (child.stdin, child.stdout, child.stderr):
            stream.close()
    elapsed = time.monotonic() - start
    temps = _temp_files(tmp_path)
    others = sorted(set(os.listdir(tmp_path)) - set(temps) - {'learned.yaml'})
    print('\nkill -9 during table saves: %d kills in %.1f s, %d saves completed in all, '
          'file version %d at the end; %d kills before the first save of their child, %d '
          'after a rename but before its report, %d inside a save; corrupt %s; not the last '
          'table %s; temporary files left %d %s; other files %s'
          % (REPETITIONS, elapsed, completed_saves, version, no_save, reported_next,
             interrupted, corrupt, stale, len(temps), temps[:3], others))
    reliability_figure(
        9, 'kill -9 during table saves (write_table_file in a tight loop, 7x400 table)',
        '%d SIGKILLs at random moments (%d saves completed, %d kills inside a save): %d '
        'corrupt files, last good table loaded %d/%d times; %d temporary files left '
        '(.tmp-*.yaml, one per interrupted save, never loaded)'
        % (REPETITIONS, completed_saves, interrupted, len(corrupt),
           REPETITIONS - len(corrupt) - len(stale), REPETITIONS, len(temps)),
        '0 corrupt, the last good table loads every time')
    assert corrupt == [] and stale == []
    assert others == []
    assert completed_saves > 0, 'the children did save'
    assert interrupted > 0, 'some kills landed inside a save'
    assert len(temps) == interrupted
