"""
The documentation: generated tables current, markers in place, links that resolve.

``doc/generate.py --check`` renders every generated table from its source (the DBC, the
nodes' parameter specs, the committed run outputs in ``doc/data/``) and compares it with
the page; these tests run it on the repository's pages and on altered copies of them.
"""

import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, 'doc')
GENERATE = os.path.join(DOC, 'generate.py')
PAGES = ('nodes', 'protocol', 'method', 'results', 'mass_flow', 'reliability', 'performance',
         'development')


def check(doc_dir=DOC):
    """Run ``doc/generate.py --check`` on ``doc_dir``; return the finished process."""
    proc = subprocess.run([sys.executable, GENERATE, '--check', '--doc-dir', str(doc_dir)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    print(proc.stdout, proc.stderr)
    return proc


def test_every_generated_table_is_current():
    proc = check()
    assert proc.returncode == 0, 'stale or missing generated tables (run .venv/bin/python ' \
        'doc/generate.py):\n' + proc.stderr
    assert 'every generated table is current' in proc.stdout


@pytest.fixture
def doc_copy(tmp_path):
    """Return a copy of the doc pages (the generator still reads the repository's sources)."""
    copy = tmp_path / 'doc'
    copy.mkdir()
    for name in os.listdir(DOC):
        if name.endswith('.md'):
            shutil.copy(os.path.join(DOC, name), copy / name)
    return copy


def test_a_stale_table_is_named(doc_copy):
    page = doc_copy / 'protocol.md'
    text = page.read_text()
    assert '| VALVE_COMMAND | 0x200 | 7 |' in text
    page.write_text(text.replace('| VALVE_COMMAND | 0x200 | 7 |', '| VALVE_COMMAND | 0x200 | 8 |'))
    proc = check(doc_copy)
    assert proc.returncode == 1
    assert 'protocol.md: dbc-frames is stale' in proc.stderr
    assert proc.stderr.count('stale') == 1


def test_a_missing_or_unclosed_marker_is_named(doc_copy):
    page = doc_copy / 'results.md'
    text = page.read_text()
    text = re.sub(r'<!-- BEGIN GENERATED: demo-learning -->.*?'
                  r'<!-- END GENERATED: demo-learning -->\n', '', text, flags=re.S)
    page.write_text(text.replace('<!-- END GENERATED: offline-rows -->', ''))
    proc = check(doc_copy)
    assert proc.returncode == 1
    assert 'marker missing: <!-- BEGIN GENERATED: demo-learning -->' in proc.stderr
    assert 'results.md: BEGIN offline-rows without its END' in proc.stderr
    assert 'offline-rows --> in no doc page' not in proc.stderr


def test_regenerating_a_copy_makes_it_current(doc_copy):
    page = doc_copy / 'performance.md'
    text = page.read_text()
    start = text.index('<!-- BEGIN GENERATED: tick-budget -->')
    end = text.index('<!-- END GENERATED: tick-budget -->')
    page.write_text(text[:start] + '<!-- BEGIN GENERATED: tick-budget -->\nold\n' + text[end:])
    assert check(doc_copy).returncode == 1
    proc = subprocess.run([sys.executable, GENERATE, '--doc-dir', str(doc_copy)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert page.read_text() == text
    assert check(doc_copy).returncode == 0


def test_readme_links_every_page_and_every_link_resolves():
    with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as stream:
        readme = stream.read()
    for page in PAGES:
        assert f'(doc/{page}.md)' in readme, page
    assert 'make demo' in readme and 'make test' in readme
    broken = []
    for folder, names in ((ROOT, ['README.md']), (DOC, [f'{p}.md' for p in PAGES])):
        for name in names:
            with open(os.path.join(folder, name), encoding='utf-8') as stream:
                text = stream.read()
            for target in re.findall(r'\]\(([^)#\s]+)(?:#[^)]*)?\)', text):
                if '://' not in target and not os.path.exists(os.path.join(folder, target)):
                    broken.append(f'{name}: {target}')
    assert not broken, broken


#: Folders of the repository that are not its own text (environments, builds, runs).
_NOT_OURS = {'.git', '.venv', 'build', 'install', 'log', 'results', '.pytest_cache',
             '__pycache__'}
#: An issue number (any case), a design note or a folder outside the repository.
_UNFOLLOWABLE = re.compile(r'(?i:\bissue \d)|\bDESIGN\b|\.\./shared/')
#: Files whose text is checked for references a reader cannot follow.
_TEXT = ('.py', '.md', '.yaml', '.cfg', '.ini', '.xml', '.txt', 'Makefile', '.dbc', 'run')


def test_repository_names_no_issue_numbers_or_absent_design_notes():
    found = []
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in _NOT_OURS and not d.endswith('.egg-info')]
        for name in files:
            path = os.path.join(folder, name)
            if not name.endswith(_TEXT) or os.path.samefile(path, __file__):
                continue
            with open(path, encoding='utf-8', errors='replace') as stream:
                for n, line in enumerate(stream, 1):
                    if _UNFOLLOWABLE.search(line):
                        found.append(f'{os.path.relpath(path, ROOT)}:{n}: {line.strip()}')
    assert not found, found
