"""`scatter_combine`: several 1-D layers updated at the same indices by one variadic XLA scatter.

The miss op writes every visit into up to three layers (occupancy, miss count, traversal) at the same layer rows.
Three scatters walk the ~0.5 M indices three times; one variadic scatter (HLO allows several operands with one
index array and a combiner over all of them) walks them once, bounds-checking each index once. On captured miss-op
arguments, one core: ~2.5 ms against ~3.4 ms for the three scatters.

JAX exposes only single-operand scatters, so the variadic one is a small primitive lowered to `stablehlo.scatter`
here (`jax.extend` / `jax.interpreters.mlir` API). Where that API is missing, the same values come from one public
`.at[]` update per layer: `.add` / `.set` for ADD / SET, `.apply` for combiners that ignore their update (as the
miss op's plain-miss rules do).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

try:
    from jax.extend.core import Primitive
    from jax.extend.mlir import ir
    from jax.extend.mlir.dialects import stablehlo
    from jax.interpreters import mlir
except ImportError:   # pragma: no cover
    Primitive = None

ADD = "add"           # combiner names: old + update, and the update (the public fallback uses `.at[].add` / `.set`)
SET = "set"
_NAMED = {ADD: lambda v, u: v + u, SET: lambda v, u: u}


def _combine(fn):
    return _NAMED.get(fn, fn)


if Primitive is not None:
    _multi_scatter_p = Primitive("ftjax_multi_scatter")
    _multi_scatter_p.multiple_results = True
    _multi_scatter_p.def_impl(lambda *args, fns: jax.jit(lambda *a: _multi_scatter_p.bind(*a, fns=fns))(*args))

    @_multi_scatter_p.def_abstract_eval
    def _abstract(*args, fns):
        return [jax.core.ShapedArray(a.shape, a.dtype) for a in args[:len(fns)]]

    def _lower(ctx, *args, fns):
        n = len(fns)
        operands, idx, updates = list(args[:n]), args[n], list(args[n + 1:])
        dims = stablehlo.ScatterDimensionNumbers.get(
            update_window_dims=[], inserted_window_dims=[0], input_batching_dims=[], scatter_indices_batching_dims=[],
            scattered_dims_to_operand_dims=[0], index_vector_dim=1)
        out_types = [mlir.aval_to_ir_type(ctx.module_context, a) for a in ctx.avals_out]
        op = stablehlo.ScatterOp(out_types, operands, idx, updates, dims, indices_are_sorted=ir.BoolAttr.get(False),
                                 unique_indices=ir.BoolAttr.get(False))
        scalars = [jax.core.ShapedArray((), a.dtype) for a in ctx.avals_out]
        block = op.update_computation.blocks.append(
            *[mlir.aval_to_ir_type(ctx.module_context, s) for s in scalars + scalars])
        with ir.InsertionPoint(block):
            body = mlir.lower_fun(lambda *x: [_combine(f)(x[i], x[n + i]) for i, f in enumerate(fns)],
                                  multiple_results=True)
            outs = body(ctx.replace(avals_in=scalars + scalars, avals_out=scalars), *block.arguments)
            stablehlo.return_([o[0] if isinstance(o, (list, tuple)) else o for o in outs])
        return op.results

    mlir.register_lowering(_multi_scatter_p, _lower)
else:   # pragma: no cover
    _multi_scatter_p = None


def scatter_combine(operands, idx, updates, fns):
    """operands[i].at[idx] <- fns[i](operands[i][idx], updates[i]), one update after another in index order, for
    every i at once. operands: tuple of [C] arrays; idx: [S] int32 / uint32, entries out of range dropped; updates:
    tuple of [S] arrays of the operands' dtypes (an array that fns[i] ignores serves as a placeholder, so none is
    materialised); fns: per operand, a scalar combiner (v, u) -> v', or ADD / SET. Returns the tuple of updated
    operands.

    The public fallback (no variadic primitive) is valid for ADD, SET and combiners that ignore their update."""
    operands, updates, fns = tuple(operands), tuple(updates), tuple(fns)
    if _multi_scatter_p is None:
        def one(x, u, f):
            if f == ADD:
                return x.at[idx].add(u, mode="drop")
            if f == SET:
                return x.at[idx].set(u, mode="drop")
            return x.at[idx].apply(lambda v: f(v, None), mode="drop")
        return tuple(one(x, u, f) for x, u, f in zip(operands, updates, fns))
    return tuple(_multi_scatter_p.bind(*operands, jnp.asarray(idx)[:, None], *updates, fns=fns))
