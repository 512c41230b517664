"""Flax NNX modules behind the pure-function `Model` contract: the one bridge every model uses.

The training loop, Orbax and `jax.vmap` want parameters as a plain pytree of arrays and an apply
function without hidden state; NNX modules are objects. `functional(build)` bridges the two:
`build(rngs)` constructs the module, `init(rng)` returns its parameters as a pure nested dict,
`shapes()` the same structure of `jax.ShapeDtypeStruct`s without allocating anything, and
`bind(params)` gives a module with those parameters, to call inside jit, vmap or grad.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
from flax import nnx


@dataclasses.dataclass(frozen=True)
class Functional:
    """init(rng) -> params (a nested dict of arrays); bind(params) -> the module."""

    build: Callable[[nnx.Rngs], nnx.Module]

    @functools.cached_property
    def _structure(self):
        # eval_shape builds the structure without allocating or initialising anything; cached,
        # so that binding inside every traced call does not rebuild it.
        return nnx.split(nnx.eval_shape(lambda: self.build(nnx.Rngs(params=0))), nnx.Param)

    def init(self, rng: jax.Array) -> dict[str, Any]:
        return nnx.to_pure_dict(nnx.state(self.build(nnx.Rngs(params=rng)), nnx.Param))

    def shapes(self) -> dict[str, Any]:
        return nnx.to_pure_dict(self._structure[1])

    def bind(self, params: dict[str, Any]) -> nnx.Module:
        graphdef, abstract = self._structure
        state = jax.tree.map(lambda x: x, abstract)  # a fresh copy to fill in
        nnx.replace_by_pure_dict(state, params)
        return nnx.merge(graphdef, state)


def functional(build: Callable[[nnx.Rngs], nnx.Module]) -> Functional:
    return Functional(build)


def parameter_count(params) -> int:
    """The number of scalars in a parameter pytree (arrays or `jax.ShapeDtypeStruct`s)."""
    return sum(int(x.size) for x in jax.tree.leaves(params))
