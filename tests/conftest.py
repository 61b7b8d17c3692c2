"""Session-wide test setup: a persistent XLA compilation cache so repeated compiles are cheap."""

from __future__ import annotations

import os
import pathlib

_ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_ROOT / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("MUJOCO_GL", "egl")

FIXTURES = _ROOT / "tests" / "fixtures"


# The files that take longest on a cold compile cache, longest first (measured with --durations on a fresh
# clone). xdist (`--dist loadfile`) hands whole files to the two workers in collection order (pyproject passes
# --no-loadscope-reorder, which would otherwise sort files by their number of tests and start these few-test,
# long files last), so no long file starts near the end and leaves one worker running alone.
LONGEST_FIRST = (
    "test_train.py", "test_train_stage2.py", "test_eval_methods.py", "test_methods.py",
    "test_psr_vla.py", "test_policy_io.py", "test_serve.py", "test_train_flag.py", "test_demo.py",
    "test_parity.py", "test_cli_errors.py", "test_encoder.py", "test_stage1_learning.py", "test_pi05.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole, the rest in order


# ------------------------------------------------------------------------------------------ shared fixtures
# Built once per session and shared by the test files named; each is a real CLI run (no stand-ins).

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_training(tmp_path_factory):
    """test_train.py's small setup (a 4-episode `psr sim generate` dataset, the small random pi0.5 saved as an
    openpi checkpoint, a tokenizer, the common --set list): shared by test_train.py, test_eval_methods.py and
    test_run_phases.py."""
    from test_train import small_training_setup

    return small_training_setup(tmp_path_factory.mktemp("train"))


@pytest.fixture(scope="session")
def small_stage1_run(small_training):
    """`psr train stage1` on 1 device (this process, test_train.STEPS steps) on the small setup: the
    reference of test_train.py's resume and error tests and the run `psr eval stage1` reads in
    test_eval_methods.py."""
    import test_train

    out = small_training["root"] / "s1_1"
    assert test_train.cli.main(test_train.argv(small_training, "stage1", out)) == 0
    return out


@pytest.fixture(scope="session")
def small_psr_vla():
    """test_psr_vla.make_model(depth=SHARED_DEPTH) (the small PSR-VLA, 28 px, 3 layers) and its parameters
    at init from key 0: shared by test_psr_vla.py and test_train_flag.py (neither changes them in place).
    The init is one compiled program (op by op it compiles a few hundred small ones)."""
    import jax
    from test_psr_vla import SHARED_DEPTH, make_model

    model = make_model(depth=SHARED_DEPTH)
    return model, jax.jit(model.init)(jax.random.key(0))


@pytest.fixture(scope="session")
def random_params():
    """`draw(abstract, seed, scale=0.2)`: N(0, scale²) in every leaf of an abstract parameter tree, drawn by
    numpy, for tests whose property holds for any parameters (test_channel_masks.py, test_data_import_rlds.py):
    nothing to compile (an init compiles one random draw per leaf: 0.3 s each here at load 9), and unlike a fresh
    init no gate or norm starts at zero, so every path the masks must cut carries a signal."""
    import jax
    import numpy as np

    def draw(abstract, seed: int, scale: float = 0.2):
        rng = np.random.RandomState(seed)
        return jax.tree.map(lambda a: (scale * rng.standard_normal(a.shape)).astype(a.dtype), abstract)

    return draw
