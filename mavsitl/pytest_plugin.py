"""mavsitl's pytest plugin (installed with the package, as the ``pytest11`` entry point ``mavsitl``).

A project's own ``pytest`` flies its scenarios beside its unit tests:

- ``pytest --mavsitl-scenarios=DIR`` (with ``=``: pytest would take a separate value for a path
  when it looks for the project's ini file) collects every scenario file below DIR (``*.toml`` with
  ``duration_s``) as test items, one per seed (``--mavsitl-seeds 1..20`` over the files' own
  ``seeds``), named ``<name>.seed<N>``; a failing item prints the checks as ``mavsitl mission`` does,
  and a file that does not load is a failing item naming the field. Every item has the marker
  ``mavsitl`` (``-m "not mavsitl"`` leaves the flights out).
- the fixture ``mavsitl_scenario`` flies a file or an inline table (a dict of the file's fields) in
  the test's process and returns a :class:`mavsitl.scenario.api.Result`::

      def test_hover_holds(mavsitl_scenario):
          r = mavsitl_scenario("scenarios/hover.toml", seed=3)
          assert r.passed, r.summary()
          assert r.check("max_tilt_deg").measured < 5.0

Loading the plugin imports pytest only; mavsitl's simulator is imported when a scenario flies, so a
test run that flies none pays nothing for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest


def pytest_addoption(parser: Any) -> None:
    group = parser.getgroup("mavsitl", "mavsitl flight scenarios")
    group.addoption("--mavsitl-scenarios", action="append", default=[], metavar="DIR",
                    help="collect every mavsitl scenario file below DIR as a test item (repeatable)")
    group.addoption("--mavsitl-seeds", default=None, metavar="A..B|A,B,...",
                    help="fly each collected scenario once per seed (over the files' own seeds)")


def pytest_configure(config: Any) -> None:
    dirs = [Path(d).expanduser() for d in config.getoption("mavsitl_scenarios") or ()]
    for d in dirs:
        if not d.is_dir():
            raise pytest.UsageError(f"--mavsitl-scenarios: {d} is not a directory")
    seeds = config.getoption("mavsitl_seeds")
    if seeds is not None:
        from mavsitl.config import ConfigError
        from mavsitl.scenario.spec import parse_seeds

        try:
            seeds = parse_seeds(seeds, "--mavsitl-seeds")
        except ConfigError as exc:
            raise pytest.UsageError(str(exc)) from None
    config.addinivalue_line("markers", "mavsitl: a mavsitl flight scenario (deselect with -m 'not mavsitl')")
    for d in dirs:
        if not d.resolve().is_relative_to(config.rootpath):
            # pytest takes the option's value for a path when it looks for the rootdir and ini file.
            import warnings

            warnings.warn(f"--mavsitl-scenarios {d}: outside the rootdir {config.rootpath}; give it as "
                          f"--mavsitl-scenarios={d} so pytest keeps finding the project's ini file",
                          pytest.PytestConfigWarning, stacklevel=1)
    config.stash[_DIRS] = [d.resolve() for d in dirs]
    config.stash[_SEEDS] = seeds
    # Collect the directories even when the command line names other paths (or none: testpaths).
    for d in dirs:
        if str(d) not in config.args:
            config.args.append(str(d))


_DIRS = pytest.StashKey[list]()
_SEEDS = pytest.StashKey[Any]()


def pytest_collect_file(file_path: Path, parent: Any) -> Any:
    dirs = parent.config.stash.get(_DIRS, [])
    if file_path.suffix != ".toml" or not dirs:
        return None
    resolved = file_path.resolve()
    if not any(resolved.is_relative_to(d) for d in dirs) or not _is_scenario(file_path):
        return None
    return ScenarioFile.from_parent(parent, path=file_path)


def _is_scenario(path: Path) -> bool:
    import tomllib

    from mavsitl.scenario.suite import _SCENARIO_KEYS

    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return True  # a broken scenario file is a failing item, not a silent skip
    return "duration_s" in table or bool(_SCENARIO_KEYS & set(table))


class ScenarioFile(pytest.File):
    """A scenario file: one item per seed, or one failing item when the file does not load."""

    def collect(self) -> Any:
        from mavsitl.config import ConfigError
        from mavsitl.scenario.spec import load_scenario

        try:
            scn = load_scenario(self.path)
        except ConfigError as exc:
            yield ScenarioItem.from_parent(self, name=self.path.stem, scenario=None, seed=0, error=str(exc))
            return
        for seed in self.config.stash.get(_SEEDS, None) or scn.seeds or (scn.spec.seed,):
            yield ScenarioItem.from_parent(self, name=f"{scn.name}.seed{seed}", scenario=scn, seed=seed)


class ScenarioFailed(Exception):
    """A scenario run that did not pass (its summary is the message)."""


class ScenarioItem(pytest.Item):
    def __init__(self, *, scenario: Any, seed: int, error: str = "", **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.scenario, self.seed, self.error = scenario, seed, error
        self.add_marker("mavsitl")

    def runtest(self) -> None:
        if self.error:
            raise ScenarioFailed(self.error)
        from mavsitl.scenario.api import run

        result = run(self.scenario, seed=self.seed)
        for q, v in result.draw.items():
            self.user_properties.append((f"draw.{q}", v))
        for c in result.checks:
            if isinstance(c.measured, int | float) and not isinstance(c.measured, bool):
                self.user_properties.append((c.name, c.measured))
        if not result.passed:
            raise ScenarioFailed(result.summary()
                                 + f"\nre-run: mavsitl mission {self.path} --seed {self.seed}")

    def repr_failure(self, excinfo: Any, style: Any = None) -> str:
        if isinstance(excinfo.value, ScenarioFailed):
            return str(excinfo.value)
        return super().repr_failure(excinfo, style)

    def reportinfo(self) -> tuple[Path, int | None, str]:
        return self.path, None, f"mavsitl scenario {self.name}"


@pytest.fixture
def mavsitl_scenario() -> Any:
    """``fly(source, *, seed=None, speed="scenario", base_dir=None) -> Result``: one run of a scenario
    file, a table of its fields or a loaded Scenario, in this process
    (:func:`mavsitl.scenario.api.run`)."""
    from mavsitl.scenario.api import run

    def fly(source: Any, *, seed: int | None = None, speed: Any = "scenario", base_dir: Any = None) -> Any:
        return run(source, seed=seed, speed=speed, base_dir=base_dir)

    return fly
