"""openpi_bridge.checkpoint on openpi's own fixture checkpoints (float32 and bfloat16)."""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap

import jax
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import traverse_util

from openpi_bridge import checkpoint as ck

FIXTURE = pathlib.Path(__file__).resolve().parent / "fixtures" / "openpi_pi05_tiny_a"
F32, BF16 = FIXTURE / "params", FIXTURE / "params_bf16"
_ROOT = pathlib.Path(__file__).resolve().parents[1]


def _abstract(dtype: str | None = None) -> dict:
    """The expected tree from meta.json -> params (written by openpi when it built the fixture)."""
    rows = json.loads((FIXTURE / "meta.json").read_text())["params"]
    return ck.unflatten_params(
        {r["path"]: jax.ShapeDtypeStruct(tuple(r["shape"]), dtype or r["dtype"]) for r in rows}
    )


def _bits(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    return x.view({2: np.uint16, 4: np.uint32}[x.dtype.itemsize])


def _assert_bit_identical(a: dict, b: dict) -> None:
    fa, fb = ck.flatten_params(a), ck.flatten_params(b)
    assert sorted(fa) == sorted(fb)
    for p in fa:
        x, y = np.asarray(fa[p]), np.asarray(fb[p])
        assert x.dtype == y.dtype and x.shape == y.shape, p
        np.testing.assert_array_equal(_bits(x), _bits(y), err_msg=p)


@pytest.fixture(scope="module")
def f32_params() -> dict:
    return ck.load_params(F32, _abstract())


@pytest.fixture(scope="module")
def bf16_params() -> dict:
    return ck.load_params(BF16, _abstract("bfloat16"))


def _openpi_restore_params(params_path, *, restore_type=jax.Array, dtype=None) -> dict:
    """openpi's `restore_params` reading sequence (openpi/models/model.py), re-implemented.

    The one adaptation: orbax 0.12's `metadata()` returns a StepMetadata (openpi's pinned 0.11 returned the
    tree), so the tree is taken from `.item_metadata`.
    """
    params_path = pathlib.Path(params_path).resolve()
    sharding = None
    if restore_type is jax.Array:
        mesh = jax.sharding.Mesh(jax.devices(), ("x",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    with ocp.PyTreeCheckpointer() as ckptr:
        metadata = ckptr.metadata(params_path)
        metadata = getattr(metadata, "item_metadata", metadata)
        item = {"params": metadata["params"]}
        restore_args = jax.tree.map(
            lambda _: ocp.ArrayRestoreArgs(sharding=sharding, restore_type=restore_type, dtype=dtype), item
        )
        params = ckptr.restore(params_path, ocp.args.PyTreeRestore(item=item, restore_args=restore_args))[
            "params"
        ]
    flat = traverse_util.flatten_dict(params)
    if all(kp[-1] == "value" for kp in flat):
        flat = {kp[:-1]: v for kp, v in flat.items()}
    return traverse_util.unflatten_dict(flat)


# ----------------------------------------------------------------------------------------------------------
# reading the fixtures


@pytest.mark.parametrize(("ckpt", "dtype"), [(F32, "float32"), (BF16, "bfloat16")])
def test_read_param_metadata_matches_meta_json(ckpt, dtype):
    rows = json.loads((FIXTURE / "meta.json").read_text())["params"]
    meta = ck.read_param_metadata(ckpt)
    assert meta == {r["path"]: (tuple(r["shape"]), np.dtype(dtype)) for r in rows}
    assert sum(int(np.prod(s)) for s, _ in meta.values()) == 434_560  # meta.json -> num_params


def test_load_returns_numpy_tree_of_the_stored_dtype(f32_params, bf16_params):
    flat32, flat16 = ck.flatten_params(f32_params), ck.flatten_params(bf16_params)
    assert len(flat32) == 51
    assert all(type(v) is np.ndarray and v.dtype == np.float32 for v in flat32.values())
    assert all(type(v) is np.ndarray and v.dtype == ml_dtypes.bfloat16 for v in flat16.values())
    assert f32_params["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"].shape == (6, 4, 64, 16)
    # The bf16 fixture is the float32 one rounded to nearest-even (what ml_dtypes' astype does).
    _assert_bit_identical(jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16), f32_params), bf16_params)


def test_bf16_upcast_on_load_equals_numpy_upcast(bf16_params, f32_params):
    upcast = ck.load_params(BF16, _abstract(), dtype=np.float32)
    _assert_bit_identical(upcast, jax.tree.map(lambda x: x.astype(np.float32), bf16_params))
    downcast = ck.load_params(F32, _abstract("bfloat16"), dtype="bfloat16")
    _assert_bit_identical(downcast, bf16_params)


def test_load_onto_shardings(f32_params):
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("fsdp",))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    out = ck.load_params(BF16, _abstract(), dtype=jax.numpy.float32, shardings=replicated)
    leaves = ck.flatten_params(out)
    assert all(isinstance(v, jax.Array) and v.sharding == replicated for v in leaves.values())
    np.testing.assert_array_equal(
        np.asarray(leaves["PaliGemma/llm/embedder/input_embedding"]),
        ck.flatten_params(f32_params)["PaliGemma/llm/embedder/input_embedding"].astype(ml_dtypes.bfloat16),
    )
    # A pytree of shardings, one per parameter; a missing entry is an error naming the paths.
    tree = jax.tree.map(lambda _: replicated, _abstract())
    out = ck.load_params(F32, shardings=tree)
    _assert_bit_identical(jax.tree.map(np.asarray, out), f32_params)
    del tree["action_in_proj"]
    with pytest.raises(ValueError, match=r"shardings has no entry for 2 parameters .*action_in_proj/bias"):
        ck.load_params(F32, shardings=tree)


def test_load_across_device_counts_fsdp_8_devices(tmp_path):
    """Restore onto an 8-device (2, 4) mesh with FSDP-sharded leaves, in a fresh process."""
    script = textwrap.dedent(
        f"""
        import jax, numpy as np
        from jax.sharding import NamedSharding, PartitionSpec as P
        from openpi_bridge import checkpoint as ck
        mesh = jax.make_mesh((2, 4), ("batch", "fsdp"), axis_types=(jax.sharding.AxisType.Auto,) * 2)
        meta = ck.read_param_metadata({str(BF16)!r})
        def rule(shape):  # shard the largest axis divisible by 4 along fsdp
            axes = [i for i in np.argsort(shape)[::-1] if shape[i] % 4 == 0]
            spec = [None] * len(shape)
            if axes:
                spec[axes[0]] = "fsdp"
            return NamedSharding(mesh, P(*spec))
        shardings = ck.unflatten_params({{p: rule(s) for p, (s, _) in meta.items()}})
        out = ck.flatten_params(ck.load_params({str(BF16)!r}, dtype="float32", shardings=shardings))
        ref = ck.flatten_params(ck.load_params({str(BF16)!r}, dtype="float32"))
        w = out["PaliGemma/llm/layers/mlp/gating_einsum"]
        assert len(w.addressable_shards) == 8 and w.sharding.spec != P(), w.sharding
        assert w.addressable_shards[0].data.size * 4 == w.size
        for p in ref:
            np.testing.assert_array_equal(np.asarray(out[p]), ref[p], err_msg=p)
        print("OK", len(out))
        """
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=8", "JAX_PLATFORMS": "cpu"}
    res = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK 51" in res.stdout


# ----------------------------------------------------------------------------------------------------------
# saving


@pytest.mark.parametrize("which", ["f32", "bf16"])
def test_save_load_round_trip_is_bit_identical(tmp_path, which, f32_params, bf16_params):
    params = {"f32": f32_params, "bf16": bf16_params}[which]
    ck.save_params(tmp_path / "params", params)
    assert ck.read_param_metadata(tmp_path / "params") == ck.read_param_metadata(
        F32 if which == "f32" else BF16
    )
    _assert_bit_identical(ck.load_params(tmp_path / "params"), params)
    # jax.Array leaves (e.g. straight from training) are saved the same way.
    ck.save_params(tmp_path / "from_jax", jax.tree.map(jax.numpy.asarray, params))
    _assert_bit_identical(ck.load_params(tmp_path / "from_jax"), params)


def test_saved_checkpoint_reads_with_openpi_restore_sequence(tmp_path, f32_params, bf16_params):
    ck.save_params(tmp_path / "f32", f32_params)
    ck.save_params(tmp_path / "bf16", bf16_params)
    as_jax = _openpi_restore_params(tmp_path / "f32")
    assert all(isinstance(v, jax.Array) for v in jax.tree.leaves(as_jax))
    _assert_bit_identical(jax.tree.map(np.asarray, as_jax), f32_params)
    upcast = _openpi_restore_params(tmp_path / "bf16", restore_type=np.ndarray, dtype=np.float32)
    _assert_bit_identical(upcast, jax.tree.map(lambda x: x.astype(np.float32), bf16_params))
    # And the fixtures themselves read the same through both paths.
    _assert_bit_identical(_openpi_restore_params(F32, restore_type=np.ndarray), f32_params)


def test_save_refuses_to_clobber_and_to_narrow(tmp_path, f32_params):
    ck.save_params(tmp_path / "p", {"a": np.ones((2,), np.float32)})
    with pytest.raises(FileExistsError, match=r"/p already exists; pass overwrite=True"):
        ck.save_params(tmp_path / "p", f32_params)
    ck.save_params(tmp_path / "p", {"b": np.zeros((3,), np.float32)}, overwrite=True)
    assert ck.read_param_metadata(tmp_path / "p") == {"b": ((3,), np.dtype("float32"))}
    with pytest.raises(TypeError, match=r"save_params: w/x has dtype float64, which jax stores as float32"):
        ck.save_params(tmp_path / "q", {"w": {"x": np.zeros(2)}})
    with pytest.raises(TypeError, match=r"save_params: w is a str, expected an array"):
        ck.save_params(tmp_path / "q", {"w": "nope"})


def test_nnx_value_suffix_is_stripped(tmp_path, f32_params):
    """openpi training's save_state writes nnx.State: every path ends in `value`."""
    with_value = jax.tree.map(lambda x: {"value": jax.numpy.asarray(x)}, f32_params)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save((tmp_path / "params").resolve(), args=ocp.args.PyTreeSave({"params": with_value}))
    assert ck.read_param_metadata(tmp_path / "params") == ck.read_param_metadata(F32)
    _assert_bit_identical(ck.load_params(tmp_path / "params", _abstract()), f32_params)
    out = ck.load_params(tmp_path / "params", _abstract("bfloat16"), dtype="bfloat16")
    _assert_bit_identical(out, jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16), f32_params))


# ----------------------------------------------------------------------------------------------------------
# bad checkpoints


def test_one_error_lists_every_mismatch():
    abstract = ck.flatten_params(_abstract())
    abstract["PaliGemma/img/embedding/kernel"] = jax.ShapeDtypeStruct((14, 14, 3, 64), np.float32)  # shape
    abstract["time_mlp_in/bias"] = jax.ShapeDtypeStruct((32,), np.float16)  # dtype
    del abstract["action_out_proj/bias"]  # -> unexpected in the checkpoint
    abstract["psr/gate"] = jax.ShapeDtypeStruct((6,), np.float32)  # -> missing from the checkpoint
    with pytest.raises(ck.CheckpointMismatchError) as info:
        ck.load_params(F32, ck.unflatten_params(abstract))
    e = info.value
    assert e.missing == ["psr/gate"] and e.unexpected == ["action_out_proj/bias"]
    assert [m[0] for m in e.mismatched] == ["PaliGemma/img/embedding/kernel", "time_mlp_in/bias"]
    msg = str(e)
    assert "1 missing, 1 unexpected, 2 mismatched" in msg and str(F32) in msg
    assert (
        "PaliGemma/img/embedding/kernel: expected shape (14, 14, 3, 64) float32, "
        "checkpoint has shape (14, 14, 3, 32) float32"
    ) in msg
    assert "time_mlp_in/bias: expected shape (32,) float16, checkpoint has shape (32,) float32" in msg
    assert isinstance(e, ValueError)


def _bad_tree(kind: str, params: dict) -> dict:
    flat = dict(ck.flatten_params(params))
    if kind == "wrong_shape":
        flat["action_in_proj/kernel"] = np.zeros((31, 32), np.float32)
    elif kind == "missing_key":
        del flat["PaliGemma/llm/final_norm_1/Dense_0/kernel"]
    elif kind == "extra_key":
        flat["PaliGemma/llm/extra/w"] = np.zeros((2,), np.float32)
    elif kind == "wrong_dtype":
        flat["time_mlp_out/kernel"] = flat["time_mlp_out/kernel"].astype(np.int32)
    return ck.unflatten_params(flat)


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        (
            "wrong_shape",
            r"action_in_proj/kernel: expected shape \(32, 32\) float32, checkpoint has shape \(31, 32\)",
        ),
        ("missing_key", r"missing in checkpoint: PaliGemma/llm/final_norm_1/Dense_0/kernel"),
        ("extra_key", r"unexpected in checkpoint: PaliGemma/llm/extra/w"),
        ("wrong_dtype", r"time_mlp_out/kernel: expected shape \(32, 32\) float32, checkpoint has .* int32"),
    ],
)
def test_bad_checkpoint_on_disk_names_the_path(tmp_path, f32_params, kind, message):
    ck.save_params(tmp_path / "params", _bad_tree(kind, f32_params))
    with pytest.raises(ck.CheckpointMismatchError, match=message) as info:
        ck.load_params(tmp_path / "params", _abstract(), dtype="float32")  # a cast does not hide int32
    assert str(tmp_path / "params") in str(info.value)


def _copy(tmp_path: pathlib.Path) -> pathlib.Path:
    dst = tmp_path / "ckpt" / "params"
    shutil.copytree(F32, dst)
    return dst


# orbax's reader threads report the failed reads again after the event loop has closed ("Event loop is
# closed", unraisable); the error that load_params raises is what this test checks.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_deleted_or_truncated_data_file_names_the_directory_and_parameter(tmp_path):
    params = _copy(tmp_path)
    # The largest OCDBT data file holds the vocabulary embedding (1024 x 64 float32).
    largest = max((p for p in params.rglob("*") if p.parent.name == "d"), key=lambda p: p.stat().st_size)
    largest.write_bytes(largest.read_bytes()[:1000])
    with pytest.raises(
        ck.CheckpointFormatError, match=r"params is truncated or corrupt: reading its arrays failed"
    ):
        ck.load_params(params)
    largest.unlink()
    with pytest.raises(ck.CheckpointFormatError, match=r"truncated or corrupt.*\(parameter ([\w/]+)\)") as info:
        ck.load_params(params)
    assert str(params) in str(info.value)
    # orbax reads arrays concurrently, so which of the file's arrays fails first varies from run to run;
    # whichever it is, the error names a real parameter path of this checkpoint.
    named = re.search(r"\(parameter ([\w/]+)\)", str(info.value)).group(1)
    assert named in ck.read_param_metadata(params)


def test_corrupt_d_file_prints_only_the_error(tmp_path):
    """A corrupt params/d/ file: the process prints the one error (and orbax's one-line warning), not the
    "RuntimeError: Event loop is closed" tracebacks of tensorstore's leftover callbacks at exit."""
    import subprocess
    import sys

    params = _copy(tmp_path)
    (data,) = (params / "d").iterdir()
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    code = ("import sys\nfrom openpi_bridge import checkpoint as ck\n"
            f"try:\n    ck.load_params({str(params)!r})\n"
            "except ck.CheckpointFormatError as e:\n    print('ERROR', e, file=sys.stderr)\n    sys.exit(2)\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert [line for line in lines if line.startswith("ERROR")] == [lines[-1]], run.stderr
    assert len(lines) <= 2 and all(line.startswith("WARNING:absl:") for line in lines[:-1]), run.stderr


def test_failed_read_leaves_no_pending_or_unretrieved_future(tmp_path):
    """A corrupt checkpoint's failed read waits for orbax's other in-flight tensorstore reads and retrieves
    their exceptions before it raises (`checkpoint._SettlingLoop`): no future is left pending (whose callback
    would fire on the closed loop) or holding an unretrieved exception (logged as "Future exception was never
    retrieved" whenever it is collected), and no callback fires late on a closed loop. Five failed reads in one
    process, each followed by a look at every asyncio future alive."""
    params = _copy(tmp_path)
    (data,) = (params / "d").iterdir()
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    code = textwrap.dedent(f"""
        import asyncio, gc, json, sys, time
        from openpi_bridge import checkpoint as ck
        def alive():
            return [o for o in gc.get_objects() if isinstance(o, asyncio.Future)]
        errors, pending, unretrieved, late = 0, 0, 0, []
        for i in range(5):
            if i == 1:  # after the first read: see every unraisable callback error, whoever hooked them before
                sys.unraisablehook = lambda u: late.append(repr(u.exc_value))
            try:
                ck.load_params({str(params)!r})
            except ck.CheckpointFormatError:
                errors += 1
            futures = alive()  # right after the raise, before anything is collected
            pending += sum(not f.done() for f in futures)
            unretrieved += sum(f.done() and not f.cancelled() and f._log_traceback for f in futures)
        time.sleep(0.5)
        gc.collect()
        print(json.dumps({{"errors": errors, "pending": pending, "unretrieved": unretrieved, "late": late}}))
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])})
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout.splitlines()[-1]) == {"errors": 5, "pending": 0, "unretrieved": 0,
                                                       "late": []}, run.stderr
    assert "Traceback" not in run.stderr and "never retrieved" not in run.stderr, run.stderr


@pytest.mark.parametrize("victim", ["_METADATA", "manifest.ocdbt", "d"])
def test_missing_metadata_gives_clear_error(tmp_path, victim):
    params = _copy(tmp_path)
    target = params / victim
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(ck.CheckpointFormatError, match=r"params is truncated") as info:
        ck.read_param_metadata(params)
    assert str(params) in str(info.value)
    with pytest.raises(ck.CheckpointFormatError, match=r"params is truncated"):
        ck.load_params(params)


def test_wrong_directory_layouts(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"checkpoint directory not found: .*/nothing"):
        ck.load_params(tmp_path / "nothing")
    params = _copy(tmp_path)
    with pytest.raises(
        ck.CheckpointFormatError, match=r"_METADATA is missing \(it holds .*ckpt/params: pass that"
    ):
        ck.load_params(params.parent)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(
            (tmp_path / "other").resolve(), args=ocp.args.PyTreeSave({"opt_state": {"mu": np.ones(2)}})
        )
    with pytest.raises(
        ck.CheckpointFormatError, match=r"other: the checkpoint has no 'params' item \(found \['opt_state'\]"
    ):
        ck.load_params(tmp_path / "other")


def test_relative_paths_work(tmp_path, monkeypatch, f32_params):
    """orbax silently finds no metadata under a relative path; load_params makes paths absolute."""
    monkeypatch.chdir(FIXTURE)
    _assert_bit_identical(ck.load_params("params"), f32_params)


def test_gcs_without_gcsfs_is_a_clear_error():
    try:
        import gcsfs  # noqa: F401

        pytest.skip("gcsfs is installed")
    except ImportError:
        pass
    with pytest.raises(
        ImportError, match=r"gs://bucket/params needs fsspec and gcsfs.*pip install 'psr-jax\[gcs\]'"
    ):
        ck.load_params("gs://bucket/params")
