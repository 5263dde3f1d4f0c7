"""The product never imports the development tools of ``poppet_valve_ros.testing``."""

import ast
import os

import pytest

#: Root of the package sources.
PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       'poppet_valve_ros')
#: Subpackages of the product: nodes and core.
PRODUCT = ('nodes', 'bridge', 'controllers', 'can_codec', 'firmware', 'valve_model')
#: The development tools' package.
TESTING = 'poppet_valve_ros.testing'


def _modules(subpackage):
    for folder, _, files in os.walk(os.path.join(PACKAGE, subpackage)):
        for name in sorted(files):
            if name.endswith('.py'):
                yield os.path.join(folder, name)


def _resolve(path, node, package):
    """Return the absolute module name an ``ImportFrom`` names (relative ones resolved)."""
    if not node.level:
        return node.module or ''
    parts = ['poppet_valve_ros'] + os.path.relpath(
        os.path.dirname(path), package).split(os.sep)
    parts = parts[:len(parts) - (node.level - 1)]
    return '.'.join(parts + ([node.module] if node.module else []))


def imports_of_testing(path, package=PACKAGE):
    """
    Return the imports of ``poppet_valve_ros.testing`` in a source file.

    Parameters
    ----------
    path : str
        Python source file.
    package : str, optional
        Folder of the ``poppet_valve_ros`` package the file is in (for relative imports).

    Returns
    -------
    list of str
        ``'<line>: <module>'`` per import of the package or a module of it (function-level
        imports included).

    """
    with open(path) as source:
        tree = ast.parse(source.read(), path)
    found = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(path, node, package)
            names = [module] + ['%s.%s' % (module, alias.name) for alias in node.names]
        for name in names:
            if name == TESTING or name.startswith(TESTING + '.'):
                found.append('%d: %s' % (node.lineno, name))
                break
    return found


@pytest.mark.parametrize('subpackage', PRODUCT)
def test_product_does_not_import_the_testing_package(subpackage):
    modules = list(_modules(subpackage))
    assert modules, 'no module under poppet_valve_ros/%s' % subpackage
    offenders = {os.path.relpath(path, PACKAGE): imports_of_testing(path) for path in modules}
    offenders = {path: lines for path, lines in offenders.items() if lines}
    assert not offenders, 'the product imports %s: %r' % (TESTING, offenders)


@pytest.mark.parametrize('source, expected', [
    ('import poppet_valve_ros.testing.rig\n', ['1: poppet_valve_ros.testing.rig']),
    ('def f():\n    from poppet_valve_ros.testing import rig\n',
     ['2: poppet_valve_ros.testing']),
    ('from poppet_valve_ros import testing\n', ['1: poppet_valve_ros.testing']),
    ('from ..testing.echo_host import EchoHost\n', ['1: poppet_valve_ros.testing.echo_host']),
    ('from poppet_valve_ros import testing_tools\nimport poppet_valve_ros.nodes\n', []),
])
def test_the_scan_finds_every_form_of_import(tmp_path, source, expected):
    """The scanner sees absolute, from-, function-level and relative imports, nothing else."""
    folder = tmp_path / 'nodes'
    folder.mkdir()
    path = folder / 'mod.py'
    path.write_text(source)
    assert imports_of_testing(str(path), str(tmp_path)) == expected
