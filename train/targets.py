"""Compile targets: the devices a program is compiled for, including accelerators this machine does not have.

    cpu:N          N CPU devices of this process (simulated: `--xla_force_host_platform_device_count`)
    gpu:h100xN     N H100 SXM 80 GB (N > 8: N / 8 hosts of 8, compiled as the multi-process program)
    tpu:v5e-N      a Cloud TPU slice of N chips (v5e: 16 GiB HBM per chip; likewise v5p 95 GiB, v4 32 GiB)

N counts chips for every TPU generation (Google's v4-8 / v5p-8 name TensorCores, two per chip: that slice
is `tpu:v4-4` / `tpu:v5p-4` here; v5e names chips, so `tpu:v5e-16` is the v5litepod-16).

GPU and TPU devices are deviceless (`jax.experimental.topologies`): lowering for them runs XLA's GPU
compiler (JAX's CUDA plugin: the `cuda12` extra) or the TPU compiler in libtpu (the `tpu` extra) on this
machine, with no accelerator attached, as MaxText's `train_compile.py` does for TPU topologies. The
memory and FLOP figures are the target's (`memory_bytes`, dense bf16 peak `bf16_flops` per chip, from the
vendors' data sheets) and are what `psr plan` checks a compiled program against.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

from openpi_bridge.errors import ExpectedError

GiB = 2**30


class TargetError(ExpectedError, ValueError):
    """A --target that does not parse, or whose compiler is not installed here (one line, exit 2)."""


class GpuTargetError(TargetError, RuntimeError):
    """A gpu target without JAX's CUDA plugin (the deviceless GPU compile needs its compiler)."""


# A deviceless compile cannot autotune, and without autotuning XLA's Triton GEMM emitter fails to tile some of
# the train steps' small matmuls ("Couldn't find output tile sizes"): every GPU program uses cuBLAS GEMMs.
GPU_COMPILER_OPTIONS: Mapping[str, Any] = {"xla_gpu_enable_triton_gemm": False}
# XLA's GPU device description (stream_executor GpuTargetConfigProto, text form) of an H100 SXM 80 GB:
# what a deviceless compile needs instead of querying a device (SM 9.0, 132 SMs, 50 MiB L2, 79.1 GiB).
H100_TARGET = """
gpu_device_info {
  cuda_compute_capability { major: 9 minor: 0 }
  core_count: 132
  fpus_per_core: 128
  threads_per_warp: 32
  threads_per_block_limit: 1024
  threads_per_core_limit: 2048
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  shared_memory_per_block: 49152
  shared_memory_per_block_optin: 232448
  shared_memory_per_core: 233472
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
  l2_cache_size: 52428800
  memory_bandwidth: 3352320000000
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 8 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""
H100_PER_HOST = 8  # an HGX / DGX H100 node


@dataclasses.dataclass(frozen=True)
class Chip:
    """One accelerator: its memory (the fit check) and dense bfloat16 peak (the step-time estimate)."""

    name: str
    memory_bytes: int
    bf16_flops: float  # dense bf16 FLOP/s per chip (data sheet)
    per_host: int  # chips per host of a multi-host slice


CHIPS: Mapping[str, Chip] = {
    "h100": Chip("H100 SXM 80 GB", 80 * GiB, 989e12, H100_PER_HOST),
    "v5e": Chip("TPU v5e", 16 * GiB, 197e12, 4),
    "v5p": Chip("TPU v5p", 95 * GiB, 459e12, 4),
    "v4": Chip("TPU v4", 32 * GiB, 275e12, 4),
}


@dataclasses.dataclass(frozen=True)
class Target:
    spec: str  # as given, e.g. "gpu:h100x8"
    platform: str  # "cpu" | "gpu" | "tpu"
    chip: str  # "cpu" or a CHIPS key
    count: int  # devices (chips)

    @property
    def info(self) -> Chip | None:
        return CHIPS.get(self.chip)

    @property
    def hosts(self) -> int:
        return 1 if self.info is None else max(1, math.ceil(self.count / self.info.per_host))

    @property
    def memory_bytes(self) -> int | None:
        return None if self.info is None else self.info.memory_bytes

    @property
    def bf16_flops(self) -> float | None:
        return None if self.info is None else self.info.bf16_flops

    def compiler_options(self) -> dict[str, Any] | None:
        return dict(GPU_COMPILER_OPTIONS) if self.platform == "gpu" else None

    def devices(self) -> list[Any]:
        """The target's devices, process by process (deviceless for gpu / tpu)."""
        if self.platform == "cpu":
            import jax

            have = jax.devices("cpu")
            if len(have) < self.count:
                raise TargetError(f"--target {self.spec}: this process has {len(have)} CPU devices (set "
                                  f"XLA_FLAGS=--xla_force_host_platform_device_count={self.count} before jax starts)")
            return list(have[: self.count])
        if self.platform == "gpu":
            return gpu_devices(self.count, what=f"--target {self.spec}")
        return tpu_devices(self.chip, self.count, what=f"--target {self.spec}")


_SPEC = re.compile(r"^(?:(cpu):(\d+)|(gpu):(h100)x(\d+)|(tpu):(v5e|v5p|v4)-(\d+))$")


def parse_target(spec: str) -> Target:
    m = _SPEC.match(spec.strip().lower())
    if m is None:
        raise TargetError(f"--target {spec!r}: expected cpu:N, gpu:h100xN or tpu:v5e-N / tpu:v5p-N / tpu:v4-N")
    g = [x for x in m.groups() if x is not None]
    platform, chip, n = (g[0], "cpu", int(g[1])) if g[0] == "cpu" else (g[0], g[1], int(g[2]))
    if n < 1:
        raise TargetError(f"--target {spec}: needs at least one device")
    if platform == "gpu" and n > H100_PER_HOST and n % H100_PER_HOST:
        raise TargetError(f"--target {spec}: more than {H100_PER_HOST} H100s come in whole hosts of "
                          f"{H100_PER_HOST} (N a multiple of {H100_PER_HOST})")
    if platform == "tpu":
        tpu_shape(chip, n, spec)  # checks N
    return Target(spec=spec, platform=platform, chip=chip, count=n)


def gpu_devices(count: int, *, what: str = "--target gpu") -> list[Any]:
    """`count` deviceless H100s (`H100_TARGET`); more than 8 are count / 8 hosts of 8, whose devices carry
    their process index, so a program over them is the multi-process one. Lowering for them runs XLA's GPU
    compiler on this machine, no GPU needed."""
    import jax
    from jax.experimental import topologies

    hosts, per_host = (1, count) if count <= H100_PER_HOST else (count // H100_PER_HOST, H100_PER_HOST)
    try:
        # "slices x hosts per slice x devices per host" (XLA's GPU topology string)
        topology = topologies.get_topology_desc(platform="cuda", target_config=H100_TARGET,
                                                topology=f"1x{hosts}x{per_host}")
    except (NotImplementedError, RuntimeError) as err:
        raise GpuTargetError(
            f"{what} needs JAX's CUDA plugin for a deviceless GPU compile (pip install -e \".[cuda12]\", or "
            f"\"jax-cuda12-plugin[with-cuda]=={jax.__version__}\"; not a project dependency): "
            f"{' '.join(str(err).split())[:300]}") from err
    return list(topology.devices)


def tpu_shape(chip: str, n: int, spec: str = "") -> tuple[int, ...]:
    """The slice's chip grid: v5e is 2-D (4x4 for 16 chips), v4 / v5p 3-D (2x2x4), as Cloud TPU shapes them."""
    dims = 2 if chip == "v5e" else 3
    if n & (n - 1):
        raise TargetError(f"--target {spec or chip}: TPU slices have a power-of-two chip count, got {n}")
    shape = [1] * dims
    i = 0
    for _ in range(int(math.log2(n))):  # double the axes in turn: 2x2(x1), 2x4, 4x4, ...
        shape[i % dims] *= 2
        i += 1
    grid = sorted(shape)
    return tuple([d for d in grid if d > 1] + [d for d in grid if d == 1])  # 2x2x1, 2x2x4, 4x4


def tpu_devices(chip: str, count: int, *, what: str = "--target tpu") -> list[Any]:
    """A deviceless Cloud TPU slice (libtpu's compiler through `jax.experimental.topologies`, MaxText's way)."""
    from jax.experimental import topologies

    shape = tpu_shape(chip, count)
    per_host = (2, 2, 1) if count >= 4 else (1, 1, 1) if count == 1 else (2, 1, 1)
    name = f"{chip}:{'x'.join(map(str, shape))}"
    try:
        topology = topologies.get_topology_desc(
            topology_name=name, platform="tpu", chip_config_name="megacore" if chip in ("v4", "v5p") else "default",
            chips_per_host_bounds=per_host, num_slices=1)
    except Exception as err:  # libtpu missing or refusing raises many types; the message is what the user needs
        raise TargetError(f"{what}: a deviceless TPU compile needs libtpu (pip install -e \".[tpu]\"); "
                          f"topology {name}: {type(err).__name__}: {' '.join(str(err).split())[:300]}") from err
    return list(topology.devices)


def memory_of(compiled: Any) -> dict[str, int]:
    """Per-device bytes of a compiled program: argument + output + temp - alias (`bytes_per_device`), the
    parts, and XLA's `peak` where the backend reports one (else the sum)."""
    m = compiled.memory_analysis()
    mem = {k: int(getattr(m, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp", "alias", "generated_code")}
    total = mem["argument"] + mem["output"] + mem["temp"] - mem["alias"]
    peak = int(getattr(m, "peak_memory_in_bytes", 0) or 0)
    return {"bytes_per_device": total, **mem, "peak": peak or total}
