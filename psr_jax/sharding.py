"""The one mesh and the one sharding rule (ARCHITECTURE contract 6: sharding is a rule, not a rewrite).

Mesh axes are openpi's: ("batch", "fsdp"). Parameters and optimizer state follow one path-free rule:
a leaf with at least `min_size` elements is split along the *largest* of its axes that the fsdp axis
size divides (FSDP / ZeRO-3 style: each device holds 1/F of it and XLA all-gathers it where it is used);
smaller leaves, and leaves with no divisible axis, are replicated. Batches are split along their leading
axis over both mesh axes, so every device gets B / (batch x fsdp) examples.

The same code runs on 1 CPU (a 1 x 1 mesh: every spec is trivially satisfied), on simulated CPU devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=8`) and on a multi-host cluster (after
`jax.distributed.initialize`, `jax.devices()` lists every process's devices).

Mesh axes use `AxisType.Auto` (GSPMD propagation): with jax 0.10's default Explicit axes the model's
reshapes of sharded image batches fail to type-check (see STACK.md).

No einsums here. Letters: B global batch, F fsdp axis size, D data-parallel size (batch x fsdp).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from openpi_bridge.errors import ExpectedError

BATCH_AXIS = "batch"
FSDP_AXIS = "fsdp"
MESH_AXES = (BATCH_AXIS, FSDP_AXIS)
DATA_AXES = (BATCH_AXIS, FSDP_AXIS)  # a batch's leading axis is split over both
DEFAULT_MIN_SIZE = 2**20  # our choice: leaves under 1 Mi elements are replicated (openpi's rule of thumb: 4 MiB f32)


class MeshSpecError(ExpectedError, ValueError):
    """A `--mesh` string that does not parse, or does not fit the devices at hand."""


@dataclasses.dataclass(frozen=True)
class MeshShape:
    """batch x fsdp; None for one of them means "all the devices the other leaves"."""

    batch: int | None = 1
    fsdp: int | None = None

    @classmethod
    def parse(cls, text: str | None) -> MeshShape:
        """`"batch=2,fsdp=4"`, `"fsdp=8"`, `"batch=8"`, `""` / None (all devices on fsdp)."""
        if text is None or not text.strip():
            return cls()
        sizes: dict[str, int | None] = {}
        for part in text.split(","):
            m = re.fullmatch(r"\s*(\w+)\s*=\s*(-1|\d+)\s*", part)
            if m is None:
                raise MeshSpecError(f"--mesh: cannot parse {part!r} in {text!r}; expected e.g. batch=2,fsdp=4")
            name, value = m.group(1), int(m.group(2))
            if name not in MESH_AXES:
                raise MeshSpecError(f"--mesh: unknown axis {name!r} in {text!r}; axes are {', '.join(MESH_AXES)}")
            if value == 0:
                raise MeshSpecError(f"--mesh: axis {name} must be >= 1 (or -1 for the rest), got 0")
            sizes[name] = None if value == -1 else value
        if "batch" in sizes and "fsdp" not in sizes:
            sizes["fsdp"] = None
        if "fsdp" in sizes and "batch" not in sizes:
            sizes["batch"] = 1 if sizes["fsdp"] is None else None
        return cls(batch=sizes["batch"], fsdp=sizes["fsdp"])

    def resolve(self, num_devices: int) -> tuple[int, int]:
        b, f = self.batch, self.fsdp
        if b is None and f is None:
            raise MeshSpecError("--mesh: at most one axis may be -1 (the rest of the devices)")
        if b is None:
            b = num_devices // f if f and num_devices % f == 0 else -1
        if f is None:
            f = num_devices // b if b and num_devices % b == 0 else -1
        if b < 1 or f < 1 or b * f != num_devices:
            raise MeshSpecError(f"--mesh batch={self.batch},fsdp={self.fsdp} does not fit {num_devices} devices "
                                f"(batch x fsdp must equal the device count)")
        return b, f


def make_mesh(shape: MeshShape | str | None = None, devices: Sequence[Any] | None = None) -> Mesh:
    """The ("batch", "fsdp") mesh over `devices` (default: every device of every process)."""
    if not isinstance(shape, MeshShape):
        shape = MeshShape.parse(shape)
    devices = list(jax.devices() if devices is None else devices)
    b, f = shape.resolve(len(devices))
    grid = np.asarray(devices, dtype=object).reshape(b, f)
    return Mesh(grid, MESH_AXES, axis_types=(jax.sharding.AxisType.Auto,) * 2)


def fsdp_spec(shape: Sequence[int], fsdp_size: int, min_size: int = DEFAULT_MIN_SIZE) -> PartitionSpec:
    """The rule for one leaf: split its largest fsdp-divisible axis if it has >= `min_size` elements."""
    if fsdp_size <= 1 or math.prod(shape) < min_size:
        return PartitionSpec()
    candidates = [i for i, n in enumerate(shape) if n % fsdp_size == 0]
    if not candidates:
        return PartitionSpec()
    axis = max(candidates, key=lambda i: (shape[i], -i))  # the largest; the first of equals
    spec: list[str | None] = [None] * len(shape)
    spec[axis] = FSDP_AXIS
    return PartitionSpec(*spec)


def param_shardings(tree: Any, mesh: Mesh, min_size: int = DEFAULT_MIN_SIZE) -> Any:
    """A NamedSharding per leaf of `tree` (arrays or ShapeDtypeStructs; scalars replicated)."""
    fsdp_size = mesh.shape[FSDP_AXIS]
    return jax.tree.map(lambda x: NamedSharding(mesh, fsdp_spec(np.shape(x), fsdp_size, min_size)), tree)


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis over both mesh axes; everything else whole."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_shardings(batch: Any, mesh: Mesh) -> Any:
    """One data sharding per leaf of a batch (every leaf has the batch axis first; scalars replicated)."""
    return jax.tree.map(lambda x: data_sharding(mesh) if np.ndim(x) else replicated(mesh), batch)


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
    d = mesh.shape[BATCH_AXIS] * mesh.shape[FSDP_AXIS]
    if batch_size % d:
        raise MeshSpecError(f"global batch {batch_size} is not divisible by the mesh's data-parallel size {d} "
                            f"(batch={mesh.shape[BATCH_AXIS]} x fsdp={mesh.shape[FSDP_AXIS]})")


def bytes_per_device(tree: Any) -> dict[str, int]:
    """{device id: bytes} held by the addressable shards of the arrays in `tree`."""
    out: dict[str, int] = {}
    for leaf in jax.tree.leaves(tree):
        if not isinstance(leaf, jax.Array):
            continue
        for shard in leaf.addressable_shards:
            key = str(shard.device.id)
            out[key] = out.get(key, 0) + int(shard.data.nbytes)
    return out


def describe(tree: Mapping[str, Any] | Any) -> dict[str, int]:
    """Counts of sharded vs replicated leaves and their element totals (for the memory plan)."""
    sharded = replicated_n = sharded_elems = replicated_elems = 0
    for leaf in jax.tree.leaves(tree):
        spec = getattr(getattr(leaf, "sharding", None), "spec", PartitionSpec())
        n = int(np.prod(np.shape(leaf)))
        if any(s is not None for s in spec):
            sharded, sharded_elems = sharded + 1, sharded_elems + n
        else:
            replicated_n, replicated_elems = replicated_n + 1, replicated_elems + n
    return {"sharded_leaves": sharded, "sharded_elements": sharded_elems,
            "replicated_leaves": replicated_n, "replicated_elements": replicated_elems}
