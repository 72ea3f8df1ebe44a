"""Packaging tests for the cpi2_ros ament_python package.

* ``colcon build`` (plain and ``--symlink-install``) of a copy of the package
  sources in a throwaway workspace: executables in ``lib/cpi2_ros``, manifest,
  launch file and ament index marker in ``share``.
* ``pip install -e`` into a throwaway prefix: console scripts in ``bin/``
  (setup.cfg's ``script_dir``/``install_scripts`` must not leak into pip).
* package.xml lists the runtime dependencies that setup.py implies.
* The launch file compiles (test_launch.py checks what it starts).

No ROS install is needed: colcon-core + colcon-ros (the ``test`` extra) build
an ament_python package on their own (no ``ament_package`` needed). A build
takes about 2 s.
"""

import configparser
import functools
import importlib.metadata
import importlib.util
import json
import os
from pathlib import Path
import re
import shutil
import stat
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import pytest

pytestmark = pytest.mark.slow  # pip and colcon builds

ROOT = Path(__file__).resolve().parents[1]
PKG = 'cpi2_ros'
LAUNCH_FILE = Path('launch') / 'cpi2.launch.py'
ENTRY_POINTS = {
    'cpi2': 'cpi2_ros.cli:main',
    'simulator_node': 'cpi2_ros.ros.simulator_node:main',
    'impedance_controller_node': 'cpi2_ros.ros.impedance_controller_node:main',
    'learner_node': 'cpi2_ros.ros.learner_node:main',
    'worker': 'cpi2_ros.ros.worker:main',
    'engine_worker': 'cpi2_ros.ros.engine_worker_node:main',
}
EXECUTABLES = tuple(ENTRY_POINTS)
# What gets copied into ws/src/cpi2_ros (items marked False are optional).
SOURCES = {
    'package.xml': True,
    'setup.py': True,
    'setup.cfg': True,
    'resource': True,
    'launch': True,
    'config': False,
    PKG: False,
    'msg_helpers': False,
}
BUILD_TIMEOUT = 300  # seconds; a build takes ~2 s

# PyPI requirement name (normalized) -> rosdep key it must appear as in
# package.xml. ros-* wheels map to the ROS package name (ros-std-msgs ->
# std_msgs) automatically, see _rosdep_key().
PYPI_TO_ROSDEP = {
    'numpy': 'python3-numpy',
    'pyyaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib',
    'tqdm': 'python3-tqdm',
}
# Requirements that have no rosdep key (pip only); keep this list short.
NO_ROSDEP_KEY = {'mcap', 'mcap-ros2-support'}


# --------------------------------------------------------------------------
# helpers


def _copy_sources(dst):
    dst.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name, required in SOURCES.items():
        src = ROOT / name
        if not src.exists():
            assert not required, f'{name} is missing from {ROOT}'
            continue
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        else:
            shutil.copy2(src, dst / name)
    return dst


def _colcon_command():
    if (
        importlib.util.find_spec('colcon_core') is None
        or importlib.util.find_spec('colcon_ros') is None
    ):
        pytest.skip('colcon-core/colcon-ros not importable (pip install -e \'.[test]\')')
    colcon = Path(sys.executable).parent / 'colcon'
    if colcon.exists():
        return [str(colcon)]
    # colcon importable but its console script is elsewhere: run it in-process
    return [
        sys.executable,
        '-c',
        'import sys; from colcon_core.command import main; sys.exit(main())',
    ]


def _build_env(tmp):
    env = os.environ.copy()
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    # Hermetic: no user colcon defaults/mixins, no sourced workspaces.
    env['COLCON_HOME'] = str(tmp / 'colcon_home')
    for var in (
        'COLCON_DEFAULTS_FILE',
        'COLCON_PREFIX_PATH',
        'AMENT_PREFIX_PATH',
        'CMAKE_PREFIX_PATH',
    ):
        env.pop(var, None)
    return env


def _colcon_build(ws, *extra_args):
    cmd = _colcon_command() + [
        '--log-base',
        str(ws / 'log'),
        'build',
        '--base-paths',
        str(ws / 'src'),
        '--build-base',
        str(ws / 'build'),
        '--install-base',
        str(ws / 'install'),
        *extra_args,
    ]
    start = time.monotonic()
    proc = subprocess.run(
        cmd,
        cwd=ws,
        env=_build_env(ws),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=BUILD_TIMEOUT,
    )
    elapsed = time.monotonic() - start
    if proc.returncode != 0:
        pkg_log = ws / 'log' / 'latest_build' / PKG / 'stdout_stderr.log'
        details = pkg_log.read_text(errors='replace') if pkg_log.exists() else ''
        pytest.fail(
            f'colcon build failed ({proc.returncode}): {cmd}\n'
            f'{proc.stdout[-5000:]}\n--- {pkg_log} ---\n{details[-5000:]}'
        )
    return ws / 'install' / PKG, elapsed


def _make_ws(tmp_path_factory, name):
    ws = tmp_path_factory.mktemp(name)
    _copy_sources(ws / 'src' / PKG)
    return ws


def _assert_executables(bin_dir):
    for exe in EXECUTABLES:
        path = bin_dir / exe
        assert path.is_file(), f'{path} not installed'
        assert os.access(path, os.X_OK), f'{path} is not executable'
        assert path.stat().st_mode & stat.S_IXUSR


def _canonical(name):
    return re.sub(r'[-_.]+', '-', name).lower()


def _requirement_name(req):
    return _canonical(re.split(r'[\s\[<>=!~;@]', req.strip(), maxsplit=1)[0])


def _rosdep_key(pypi_name):
    if pypi_name in PYPI_TO_ROSDEP:
        return PYPI_TO_ROSDEP[pypi_name]
    if pypi_name.startswith('ros-'):
        return pypi_name[len('ros-') :].replace('-', '_')
    return None


_SETUP_DRIVER = r"""
import json, sys
import setuptools
captured = {}
setuptools.setup = lambda **kw: captured.update(kw)
exec(compile(open('setup.py').read(), 'setup.py', 'exec'),
     {'__name__': '__main__', '__file__': 'setup.py'})
keys = ('name', 'version', 'install_requires', 'extras_require', 'entry_points',
        'python_requires', 'data_files')
json.dump({k: captured.get(k) for k in keys}, sys.stdout)
"""


@functools.lru_cache(maxsize=None)
def _setup_kwargs():
    """setup()'s keyword arguments, from running setup.py with setup() stubbed.

    Runs in a subprocess: importing setuptools into the test process can clash
    with a distutils imported earlier by other plugins.
    """
    proc = subprocess.run(
        [sys.executable, '-c', _SETUP_DRIVER],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _package_xml():
    return ET.parse(ROOT / 'package.xml').getroot()


# --------------------------------------------------------------------------
# colcon build


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    ws = _make_ws(tmp_path_factory, 'ws')
    prefix, elapsed = _colcon_build(ws)
    print(f'colcon build took {elapsed:.1f} s')
    return prefix


def test_colcon_build_installs_executables(colcon_install):
    _assert_executables(colcon_install / 'lib' / PKG)
    # ament_python convention: nothing in bin/ (that is where pip puts them)
    assert not (colcon_install / 'bin').exists()


def test_colcon_build_installs_share_files(colcon_install):
    share = colcon_install / 'share'
    assert (share / PKG / 'package.xml').is_file()
    assert (share / PKG / LAUNCH_FILE).is_file()
    assert (share / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    for cfg in [
        *sorted((ROOT / 'config').glob('*.yaml')),
        ROOT / 'config' / 'foxglove' / 'cpi2.json',
    ]:
        assert (share / PKG / cfg.relative_to(ROOT)).is_file(), cfg.name


def test_colcon_build_installs_python_packages(colcon_install):
    site_packages = list(colcon_install.glob('lib/python3*/site-packages'))
    assert len(site_packages) == 1, site_packages
    site_packages = site_packages[0]
    for top in (PKG, 'msg_helpers'):
        if (ROOT / top / '__init__.py').exists():
            assert (site_packages / top / '__init__.py').is_file(), top
            for sub in (ROOT / top).rglob('__init__.py'):
                rel = sub.relative_to(ROOT)
                assert (site_packages / rel).is_file(), rel
    egg_infos = list(site_packages.glob(f'{PKG}-*.egg-info'))
    assert len(egg_infos) == 1, egg_infos
    entry_points = configparser.ConfigParser()
    entry_points.read(egg_infos[0] / 'entry_points.txt')
    scripts = {k: v.replace(' ', '') for k, v in entry_points['console_scripts'].items()}
    assert scripts == ENTRY_POINTS


def test_colcon_symlink_install(tmp_path_factory):
    ws = _make_ws(tmp_path_factory, 'ws_symlink')
    prefix, _ = _colcon_build(ws, '--symlink-install')
    _assert_executables(prefix / 'lib' / PKG)
    launch = prefix / 'share' / PKG / LAUNCH_FILE
    assert launch.is_file()
    # colcon falls back to a plain install when `setup.py develop` has no
    # --editable (setuptools >= 80; colcon-core itself pins setuptools < 80).
    colcon_log = ws / 'log' / 'latest_build' / 'logger_all.log'
    if 'falling back to full install' not in colcon_log.read_text(errors='replace'):
        assert launch.is_symlink()
    assert (prefix / 'share' / PKG / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()


# --------------------------------------------------------------------------
# pip


def _can_build_editable_offline():
    """Tell whether this env's setuptools can build a PEP 660 editable wheel.

    That needs setuptools >= 64 plus bdist_wheel (built into setuptools >= 70.1, else the ``wheel``
    package). Checked via metadata, without importing setuptools here.
    """

    def version(dist):
        try:
            return tuple(int(x) for x in re.findall(r'\d+', importlib.metadata.version(dist))[:2])
        except importlib.metadata.PackageNotFoundError:
            return None

    setuptools_version = version('setuptools')
    if setuptools_version is None or setuptools_version < (64, 0):
        return False
    return setuptools_version >= (70, 1) or version('wheel') is not None


def test_pip_editable_install_puts_console_scripts_in_bin(tmp_path):
    """setup.cfg's [develop]/[install] script dirs must not affect pip -e."""
    if importlib.util.find_spec('pip') is None:
        pytest.skip('pip not available')
    src = _copy_sources(tmp_path / 'src' / PKG)
    prefix = tmp_path / 'prefix'
    cmd = [
        sys.executable,
        '-m',
        'pip',
        'install',
        '--no-deps',
        '--no-input',
        '--disable-pip-version-check',
        '--no-warn-script-location',
        # --ignore-installed: never touch an install in the running env
        '--ignore-installed',
        '--prefix',
        str(prefix),
        '-e',
        str(src),
    ]
    can_build_offline = _can_build_editable_offline()
    if can_build_offline:
        cmd[4:4] = ['--no-build-isolation', '--no-index']
    env = os.environ.copy()
    env.pop('PIP_USER', None)
    proc = subprocess.run(
        cmd,
        cwd=tmp_path,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=BUILD_TIMEOUT,
    )
    if (
        proc.returncode != 0
        and not can_build_offline
        and re.search(
            r'No matching distribution found|Could not find a version|'
            r'NewConnectionError|Network is unreachable|Temporary failure in name',
            proc.stdout,
        )
    ):
        pytest.skip(
            'no package index reachable for the isolated build env '
            '(setuptools/wheel) and no bdist_wheel available locally'
        )
    assert proc.returncode == 0, proc.stdout[-5000:]
    _assert_executables(prefix / 'bin')
    assert not (prefix / 'lib' / PKG).exists(), (
        'pip put the console scripts into lib/cpi2_ros (setup.cfg script_dir leaked)'
    )


# --------------------------------------------------------------------------
# package.xml


def test_package_xml_metadata():
    root = _package_xml()
    kwargs = _setup_kwargs()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    assert root.findtext('name') == PKG == kwargs['name']
    assert root.findtext('version') == kwargs['version'] == '0.1.0'
    assert root.findtext('license') == 'Apache-2.0'
    assert root.findtext('export/build_type') == 'ament_python'
    maintainer = root.find('maintainer')
    assert maintainer is not None and maintainer.get('email')
    assert 'python3-pytest' in {e.text for e in root.findall('test_depend')}


def test_setup_py_metadata():
    kwargs = _setup_kwargs()
    assert kwargs['python_requires'] == '>=3.10'
    scripts = dict(
        (part.strip() for part in spec.split('=', 1))
        for spec in kwargs['entry_points']['console_scripts']
    )
    assert scripts == ENTRY_POINTS
    assert set(kwargs['extras_require']) >= {'test', 'ros', 'fast'}
    data_files = {dst: srcs for dst, srcs in kwargs['data_files']}
    assert data_files['share/ament_index/resource_index/packages'] == [f'resource/{PKG}']
    assert 'package.xml' in data_files[f'share/{PKG}']
    assert str(LAUNCH_FILE) in data_files[f'share/{PKG}/launch']


def test_package_xml_lists_runtime_dependencies():
    root = _package_xml()
    exec_depends = {e.text.strip() for e in root.findall('exec_depend')} | {
        e.text.strip() for e in root.findall('depend')
    }
    kwargs = _setup_kwargs()
    requirements = list(kwargs.get('install_requires', [])) + list(
        kwargs.get('extras_require', {}).get('ros', [])
    )
    names = {_requirement_name(r) for r in requirements}
    # the ones that must be there whatever setup.py says
    assert {
        'ros-rclpy',
        'ros-std-msgs',
        'ros-geometry-msgs',
        'ros-rosgraph-msgs',
        'numpy',
    } <= names
    missing = {}
    for name in sorted(names - NO_ROSDEP_KEY):
        key = _rosdep_key(name)
        assert key is not None, (
            f'setup.py requirement {name!r} has no known rosdep key: add it to '
            'PYPI_TO_ROSDEP (and package.xml) or to NO_ROSDEP_KEY'
        )
        if key not in exec_depends:
            missing[name] = key
    assert not missing, f'package.xml lacks <exec_depend> for {missing}'
    # the launch file's imports
    assert {'launch', 'launch_ros'} <= exec_depends


# --------------------------------------------------------------------------
# launch file


def test_launch_file_compiles():
    path = ROOT / LAUNCH_FILE
    compile(path.read_text(), str(path), 'exec')
