"""The sharding rule (psr_jax.sharding): mesh strings, the FSDP leaf rule, batch placement."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from psr_jax import sharding as sh


def test_mesh_shape_parse():
    assert sh.MeshShape.parse(None).resolve(8) == (1, 8)
    assert sh.MeshShape.parse("batch=2,fsdp=4").resolve(8) == (2, 4)
    assert sh.MeshShape.parse("batch=8").resolve(8) == (8, 1)
    assert sh.MeshShape.parse("fsdp=4").resolve(8) == (2, 4)
    assert sh.MeshShape.parse("batch=-1,fsdp=2").resolve(8) == (4, 2)
    for bad, msg in (("batch=3", "does not fit 8"), ("data=2", "unknown axis 'data'"), ("batch:2", "cannot parse"),
                     ("fsdp=0", "must be >= 1")):
        with pytest.raises(sh.MeshSpecError, match=msg):
            sh.MeshShape.parse(bad).resolve(8)


def test_fsdp_rule():
    big = 2**20
    assert sh.fsdp_spec((1024, 2048), 4) == P(None, "fsdp")  # largest divisible axis
    assert sh.fsdp_spec((2048, 1024), 4) == P("fsdp", None)
    assert sh.fsdp_spec((18, 2048, 1024), 4) == P(None, "fsdp", None)  # 18 is not divisible: skip it
    assert sh.fsdp_spec((big // 2,), 4) == P()  # under the size threshold: replicated
    assert sh.fsdp_spec((3, big), 1) == P()  # no fsdp axis to split over
    assert sh.fsdp_spec((3, 5 * big // 5 + 1), 4) == P()  # nothing divisible
    assert sh.fsdp_spec((1024, 1024), 4, min_size=16) == P("fsdp", None)  # equals: the first


def test_one_device_mesh_places_everything():
    mesh = sh.make_mesh(None, jax.devices()[:1])
    tree = {"w": np.zeros((2048, 1024), np.float32), "b": np.zeros((7,), np.float32)}
    shardings = sh.param_shardings(tree, mesh)
    assert shardings["w"].spec == P()  # fsdp = 1: nothing to split
    placed = jax.device_put(tree, shardings)
    assert sh.bytes_per_device(placed) == {str(jax.devices()[0].id): 2048 * 1024 * 4 + 28}
    sh.check_batch_divisible(8, mesh)
