"""The task presets of the simulation suite, by name.

    plug_insertion       seat a plug in a spring-mounted socket with 0.4 mm radial clearance (height and
                         mount stiffness unknown)
    board_wiping         clear marks on a board while the normal force stays in the ink's band (two arms;
                         height and tilt unknown)
    press_fit_assembly   align a pin with a bushing, then press the bushing to its seat (height and
                         press-fit force unknown)

Each starts with the tool hovering above a noisy estimate of its target (vision need only be coarse);
what decides the trial is found by touch.
"""

from __future__ import annotations

import difflib

from psr_eval.sim.tasks.base import Monitor, Status, Task
from psr_eval.sim.tasks.board_wiping import BoardWiping
from psr_eval.sim.tasks.plug_insertion import PlugInsertion
from psr_eval.sim.tasks.press_fit_assembly import PressFitAssembly

from openpi_bridge.errors import ConfigError

__all__ = ["TASK_NAMES", "TASK_VERSIONS", "Monitor", "Status", "Task", "check_task_version", "get_task"]

TASK_VERSIONS: tuple[int, ...] = (2, 3)
"""The task designs `SimConfig.task_version` selects (docs/sim_tasks.md); 2 is the default."""


def check_task_version(version: int, what: str = "task version") -> int:
    """`version` if it is one of `TASK_VERSIONS`, else ConfigError (one line)."""
    if version not in TASK_VERSIONS:
        raise ConfigError(f"{what}: expected one of {'|'.join(map(str, TASK_VERSIONS))}, got {version!r}")
    return version


def _presets(version: int = 2) -> dict[str, Task]:
    check_task_version(version)
    classes = (PlugInsertion, BoardWiping, PressFitAssembly)
    tasks: list[Task] = [cls() if version == 2 else cls.version3() for cls in classes]
    by_name = {t.name: t for t in tasks}
    assert len(by_name) == len(tasks), "duplicate task names"
    return by_name


TASK_NAMES: tuple[str, ...] = tuple(_presets())


def get_task(name: str, version: int = 2) -> Task:
    """The task preset called `name` in design `version` (a miss suggests the closest names)."""
    presets = _presets(version)
    if name not in presets:
        close = difflib.get_close_matches(name, presets, n=2)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(presets)}.{hint}")
    return presets[name]
