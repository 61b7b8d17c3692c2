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

__all__ = ["TASK_NAMES", "Monitor", "Status", "Task", "get_task"]


def _presets() -> dict[str, Task]:
    tasks: list[Task] = [PlugInsertion(), BoardWiping(), PressFitAssembly()]
    by_name = {t.name: t for t in tasks}
    assert len(by_name) == len(tasks), "duplicate task names"
    return by_name


TASK_NAMES: tuple[str, ...] = tuple(_presets())


def get_task(name: str) -> Task:
    """The task preset called `name` (a miss suggests the closest names)."""
    presets = _presets()
    if name not in presets:
        close = difflib.get_close_matches(name, presets, n=2)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(presets)}.{hint}")
    return presets[name]
