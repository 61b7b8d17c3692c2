"""Parameter initialization that compiles in seconds on XLA:CPU, drawing the same random bits.

Why. A fresh init (`Pi05.init`, the PSR encoder's) draws every parameter leaf with its own
`random_fold_in` (flax derives one key per parameter) and its own `random_bits` of the leaf's shape. XLA
inlines a 20-round threefry for each of them and compiles one kernel per distinct shape and fold-in
constant: the tiny fixture's pi0.5 init compiled in ~20 s and the PSR encoder's in ~21 s on this 2-core
CPU, as long as the training step itself (docs/compile.md).

What. `batched_random(fun)` traces `fun` to a jaxpr and evaluates it again, equation by equation, with the
random primitives gathered: every `random_fold_in` / `random_split` / `random_bits` whose inputs are ready
at the same time and whose shapes and parameters agree runs as ONE vmapped call, a small `random_bits`
(at most `SMALL_DRAW` elements) draws the leading elements of a power-of-two sized 1-D draw, and the
elementwise transforms that follow (uniform -> normal -> scale -> cast) run once on the stacked draws
("lanes") before each leaf is sliced out. That is
exact for the bits: threefry's bits are a function of (key, flat element index) only
(`jax_threefry_partitionable`, JAX's default, which this module checks), so `bits(key, (m,))[:n]`
reshaped is `bits(key, shape)` for m >= n = size(shape), and vmapping a random primitive over stacked
keys computes each key's draw unchanged. The rest of the jaxpr is re-bound as it was (nested `jit`s
inlined; `scan`, `custom_jvp_call` and other higher-order equations re-bound whole, so draws inside
them are not gathered). Draws above `SMALL_DRAW` elements are left alone, so a paper-size init keeps its
per-leaf, shard-local draws and their memory profile.

The bits are identical. A float transform is identical too, except where XLA would fold two constant
factors into one for a leaf alone (e.g. normal's `sqrt(2)` and a `0.02` scale) but cannot for the rows of
a stack that leaves with other scales share: such a leaf is within one ulp (tests/test_batched_random.py).

    >>> params = jax.jit(batched_random(model.init))(jax.random.key(0))   # ~ jax.jit(model.init)(...)

Works under `jax.jit` (with `out_shardings`) and eagerly; `fun` must be traceable by `jax.make_jaxpr`
with its keyword arguments static. For shapes only, `eval_shape` skips the gathering (one trace, not two).
"""

from __future__ import annotations

import collections
import contextvars
import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

# Draws of at most this many elements are padded to a power of two (at most 2x the bits, a few MB);
# bigger ones keep their own shape (and sharding). Our choice.
SMALL_DRAW = 1 << 16
_GATHERED = frozenset({"random_bits", "random_fold_in", "random_split"})
_INLINED = frozenset({"jit", "pjit"})
# Set only inside `eval_shape` below: every `batched_random` runs the plain function it wraps.
_SHAPES_ONLY: contextvars.ContextVar[bool] = contextvars.ContextVar("batched_random_shapes_only", default=False)


@dataclasses.dataclass(eq=False)
class _Node:
    eqn: Any  # the jaxpr equation (primitive, params)
    ins: list[int]  # value ids of its inputs
    outs: list[int]  # value ids of its outputs
    missing: int = 0  # inputs not computed yet


class _Program:
    """A jaxpr flattened into one list of equations over integer value ids (nested plain `jit`s inlined)."""

    def __init__(self) -> None:
        self.nodes: list[_Node] = []
        self.known: dict[int, Any] = {}  # literals and constants
        self._next = 0

    def fresh(self) -> int:
        self._next += 1
        return self._next

    def constant(self, value: Any) -> int:
        i = self.fresh()
        self.known[i] = value
        return i

    def add(self, jaxpr: Any, consts: list[Any], in_ids: list[int]) -> list[int]:
        env: dict[Any, int] = {}

        def read(atom: Any) -> int:
            return self.constant(atom.val) if isinstance(atom, jex_core.Literal) else env[atom]

        env.update({v: self.constant(c) for v, c in zip(jaxpr.constvars, consts, strict=True)})
        env.update(zip(jaxpr.invars, in_ids, strict=True))
        for eqn in jaxpr.eqns:
            ins = [read(a) for a in eqn.invars]
            if eqn.primitive.name in _INLINED and _plain_jit(eqn.params):
                inner = eqn.params["jaxpr"]
                outs = self.add(inner.jaxpr, list(inner.consts), ins)
            else:
                outs = [self.fresh() for _ in eqn.outvars]
                self.nodes.append(_Node(eqn, ins, outs))
            env.update(zip(eqn.outvars, outs, strict=True))  # a DropVar key is never read
        return [read(a) for a in jaxpr.outvars]


def _plain_jit(params: dict[str, Any]) -> bool:
    """A nested jit that only names a function (no shardings, donation or compiler options) can be inlined."""
    unspecified = all(type(s).__name__ == "UnspecifiedValue" for s in (*params.get("in_shardings", ()),
                                                                      *params.get("out_shardings", ())))
    return (unspecified and not any(params.get("donated_invars", ())) and not params.get("compiler_options_kvs")
            and isinstance(params.get("jaxpr"), jex_core.ClosedJaxpr))


def _bind_primitive(prim: Any, params: dict[str, Any], *xs: Any) -> Any:
    return prim.bind(*xs, **params)


def _bind(eqn: Any, values: list[Any]) -> list[Any]:
    out = eqn.primitive.bind(*values, **eqn.primitive.get_bind_params(eqn.params))
    return list(out) if eqn.primitive.multiple_results else [out]


# Elementwise primitives that a leaf's draw goes through on its way to a parameter (uniform -> normal /
# truncated normal -> scaled, cast); these run once per group of leaves on the stacked draws ("lanes").
_ELEMENTWISE = frozenset({
    "abs", "add", "and", "bitcast_convert_type", "clamp", "convert_element_type", "div", "erf", "erf_inv",
    "exp", "integer_pow", "log", "log1p", "logistic", "max", "min", "mul", "neg", "nextafter", "not", "or",
    "select_n", "shift_left", "shift_right_logical", "sign", "sqrt", "rsqrt", "square", "sub", "tanh", "xor",
})


@dataclasses.dataclass(frozen=True)
class _Lane:
    """Row `row` of the stacked array `stack` (K, m): the value is its first size(shape) elements, reshaped."""

    stack: int  # id of the stacked array in `_Evaluator.stacks`
    row: int
    shape: tuple[int, ...]


def _bucket(n: int) -> int:
    return 1 << (n - 1).bit_length()


def _lane_draw(eqn: Any, values: list[Any]) -> bool:
    """A `random_bits` of one key (shape ()) and at most SMALL_DRAW elements."""
    return (eqn.primitive.name == "random_bits" and jnp.shape(values[0]) == ()
            and 0 < math.prod(eqn.params["shape"]) <= SMALL_DRAW)


def _hashable(params: dict[str, Any]) -> tuple[Any, ...] | None:
    try:
        key = tuple(sorted(params.items()))
        hash(key)
        return key
    except TypeError:
        return None


class _Evaluator:
    """Evaluates a flattened program in waves: ordinary equations as far as they can go, then the ready
    random draws gathered, then the ready elementwise equations on their lanes gathered, and so on."""

    def __init__(self, program: _Program, in_ids: list[int], args: list[Any], out_ids: list[int]) -> None:
        self.values: dict[int, Any] = dict(program.known)
        self.known = frozenset(program.known)
        self.values.update(zip(in_ids, args, strict=True))
        self.stacks: dict[int, Any] = {}
        self.sliced: dict[int, Any] = {}  # lanes already materialized for an ordinary consumer
        self.out_ids = out_ids
        # Dead-code elimination first: flax's init also traces the forward pass, whose outputs init drops.
        needed = set(out_ids)
        live: list[_Node] = []
        for node in reversed(program.nodes):
            if needed.intersection(node.outs) or node.eqn.effects:
                live.append(node)
                needed.update(node.ins)
        self.live = live[::-1]
        self.consumers: dict[int, list[_Node]] = collections.defaultdict(list)
        self.ready: collections.deque[_Node] = collections.deque()
        for node in self.live:
            waiting = {i for i in node.ins if i not in self.values}
            node.missing = len(waiting)
            for i in waiting:
                self.consumers[i].append(node)
            if not waiting:
                self.ready.append(node)

    # ---- values ----

    def concrete(self, i: int) -> Any:
        v = self.values[i]
        if not isinstance(v, _Lane):
            return v
        if i not in self.sliced:
            # The row index goes through an optimization barrier so that XLA keeps the slice dynamic: one
            # kernel per (stack, leaf shape) instead of one per leaf (a static slice bakes its offset in).
            row = jax.lax.optimization_barrier(np.int32(v.row))
            one = jax.lax.dynamic_index_in_dim(self.stacks[v.stack], row, axis=0, keepdims=False)
            self.sliced[i] = one[: math.prod(v.shape)].reshape(v.shape)
        return self.sliced[i]

    def new_stack(self, stacked: Any, shapes: list[tuple[int, ...]]) -> list[_Lane]:
        sid = len(self.stacks)
        self.stacks[sid] = stacked
        return [_Lane(sid, j, shape) for j, shape in enumerate(shapes)]

    def finish(self, node: _Node, outs: list[Any]) -> None:
        for i, v in zip(node.outs, outs, strict=True):
            self.values[i] = v
            for c in self.consumers.pop(i, ()):
                c.missing -= 1
                if c.missing == 0:
                    self.ready.append(c)

    # ---- the waves ----

    def run(self) -> list[Any]:
        done = 0
        while self.ready:
            draws: list[_Node] = []
            lanes: list[_Node] = []
            while self.ready:  # everything else, as far as it can go
                node = self.ready.popleft()
                name = node.eqn.primitive.name
                if name in _GATHERED:
                    draws.append(node)
                elif name in _ELEMENTWISE and self._on_lanes(node):
                    lanes.append(node)
                else:
                    self.finish(node, _bind(node.eqn, [self.concrete(i) for i in node.ins]))
                    done += 1
            done += self._gather_draws(draws) + self._gather_lanes(lanes)
        if done != len(self.live):  # cannot happen for a jaxpr; this guards the scheduler itself
            raise RuntimeError(f"batched_random: evaluated {done} of {len(self.live)} equations")
        return [self.concrete(i) for i in self.out_ids]

    def _on_lanes(self, node: _Node) -> bool:
        """An elementwise equation whose array inputs are lanes of one width and whose others are size 1."""
        vals = [self.values[i] for i in node.ins]
        lanes = [v for v in vals if isinstance(v, _Lane)]
        if not lanes or _hashable(node.eqn.params) is None:
            return False
        shape = lanes[0].shape
        widths = {self.stacks[v.stack].shape[1] for v in lanes}
        return (len(widths) == 1 and all(v.shape == shape for v in lanes)
                and all(isinstance(v, _Lane) or math.prod(jnp.shape(v)) == 1 for v in vals)
                and all(tuple(o.aval.shape) == shape for o in node.eqn.outvars))

    def _gather_draws(self, draws: list[_Node]) -> int:
        groups: dict[tuple[Any, ...], list[_Node]] = {}
        for node in draws:
            vals = [self.concrete(i) for i in node.ins]
            params = dict(node.eqn.params)
            lane = _lane_draw(node.eqn, vals)
            if lane:  # drawn as the leading elements of a power-of-two 1-D draw (the same bits)
                params["shape"] = (_bucket(math.prod(params["shape"])),)
            avals = tuple((jnp.shape(v), jax.typeof(v).dtype) for v in vals)
            groups.setdefault((node.eqn.primitive, tuple(sorted(params.items())), avals, lane), []).append(node)
        for (prim, params, _, lane), nodes in groups.items():
            if not lane and (len(nodes) == 1 or prim.name == "random_bits"):
                # a big draw keeps its own program (its memory and sharding as before); one alone needs no vmap
                for node in nodes:
                    self.finish(node, _bind(node.eqn, [self.concrete(i) for i in node.ins]))
                continue
            stacked = [jnp.stack([self.concrete(node.ins[k]) for node in nodes]) for k in range(len(nodes[0].ins))]
            out = jax.vmap(functools.partial(_bind_primitive, prim, dict(params)))(*stacked)
            if lane:  # the stacked draws stay stacked: their consumers run on lanes
                lanes = self.new_stack(out, [tuple(node.eqn.params["shape"]) for node in nodes])
                for node, one in zip(nodes, lanes, strict=True):
                    self.finish(node, [one])
            else:
                for j, node in enumerate(nodes):
                    self.finish(node, [out[j]])
        return len(draws)

    def _gather_lanes(self, nodes: list[_Node]) -> int:
        groups: dict[tuple[Any, ...], list[_Node]] = {}
        for node in nodes:
            kinds = tuple(
                ("lane", v.stack) if isinstance(v, _Lane) else ("one", jnp.shape(v), jax.typeof(v).dtype)
                for v in (self.values[i] for i in node.ins)
            )
            groups.setdefault((node.eqn.primitive, _hashable(node.eqn.params), kinds), []).append(node)
        for (prim, params, kinds), group in groups.items():
            shared: dict[int, Any] = {}  # operand position -> the one constant every equation uses there
            batched: list[Any] = []  # the other operands, stacked along the group
            for k, kind in enumerate(kinds):
                if kind[0] == "lane":
                    stack = self.stacks[kind[1]]
                    rows = [self.values[node.ins[k]].row for node in group]
                    batched.append(stack if rows == list(range(stack.shape[0])) else stack[jnp.asarray(rows)])
                    continue
                ones = [self.concrete(node.ins[k]) for node in group]  # a literal, a per-leaf scale
                if all(node.ins[k] in self.known for node in group) and all(np.array_equal(o, ones[0]) for o in ones):
                    shared[k] = ones[0]  # one constant: XLA folds it as it does in the unbatched program
                else:
                    batched.append(jnp.stack([jnp.reshape(o, ()) for o in ones]))
            width = next(self.stacks[kind[1]].shape[1] for kind in kinds if kind[0] == "lane")
            row = functools.partial(_lane_row, prim, dict(params), len(kinds), shared, width)
            outs = jax.vmap(row)(*batched)
            outs = outs if prim.multiple_results else [outs]
            shapes = [  # each leaf keeps its own shape
                next(self.values[i] for i in node.ins if isinstance(self.values[i], _Lane)).shape for node in group
            ]
            per_out = [self.new_stack(o, shapes) for o in outs]
            for j, node in enumerate(group):
                self.finish(node, [lanes[j] for lanes in per_out])
        return len(nodes)


def _lane_row(prim: Any, params: dict[str, Any], arity: int, shared: dict[int, Any], width: int, *xs: Any) -> Any:
    """One row of a lane group: the primitive on a (width,) lane, its size-1 operands broadcast to it."""
    it = iter(xs)
    args = [jnp.reshape(shared[k], ()) if k in shared else next(it) for k in range(arity)]
    return prim.bind(*(x if x.ndim == 1 else jnp.broadcast_to(x, (width,)) for x in args), **params)


def batched_random(fun: Callable[..., Any]) -> Callable[..., Any]:
    """`fun` with its random draws gathered (see the module docstring): the same draws, the same outputs
    up to one ulp where XLA folds a constant scale differently."""

    @functools.wraps(fun)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        if _SHAPES_ONLY.get() or not jax.config.jax_threefry_partitionable:
            # (the prefix identity of small draws needs partitionable threefry)
            return fun(*args, **kwargs)
        closed, out_shape = jax.make_jaxpr(functools.partial(fun, **kwargs), return_shape=True)(*args)
        program = _Program()
        in_ids = [program.fresh() for _ in closed.jaxpr.invars]
        out_ids = program.add(closed.jaxpr, list(closed.consts), in_ids)
        flat = _Evaluator(program, in_ids, jax.tree.leaves(args), out_ids).run()
        return jax.tree.unflatten(jax.tree.structure(out_shape), flat)

    return wrapped


def eval_shape(fun: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """`jax.eval_shape(fun, *args, **kwargs)` with every `batched_random` inside `fun` running the plain
    function it wraps. Gathering the draws changes no shape or dtype, and without it an init is traced
    once instead of twice (its jaxpr, then the gathered re-evaluation): `abstract_params()` of pi0.5 and
    of the methods, which every `psr` command calls, takes 30-60% less time. `fun` must not be, or call, a
    `jax.jit` object that is called again later (its trace cache would keep the plain trace); `batched_init`
    jits afresh on every call, so the decorated inits are safe (tests/test_batched_random.py)."""
    token = _SHAPES_ONLY.set(True)
    try:
        return jax.eval_shape(fun, *args, **kwargs)
    finally:
        _SHAPES_ONLY.reset(token)


def batched_init(method: Callable[..., Any]) -> Callable[..., Any]:
    """Decorator for `init(self, rng, ...)` methods: one jitted program with the random draws gathered.

    Inside another jit (e.g. one with `out_shardings`) the inner jit is inlined, so callers keep
    their own placement; called eagerly it compiles once instead of dispatching every draw on its own.
    """

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any) -> Any:
        return jax.jit(batched_random(functools.partial(method, self)))(*args)

    return wrapper
