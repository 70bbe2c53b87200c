"""Walk a jaxpr's equations, nested ones included, to check what a compiled program will hold."""

from __future__ import annotations

from collections.abc import Iterator

from jax.extend.core import ClosedJaxpr, Jaxpr, JaxprEqn

QR_PRIMITIVES = ("qr", "geqrf")


def equations(jaxpr: Jaxpr) -> Iterator[JaxprEqn]:
    """Every equation of ``jaxpr`` and of the jaxprs nested in its equations (scan, jit, ...)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                if isinstance(sub, ClosedJaxpr):
                    yield from equations(sub.jaxpr)
                elif isinstance(sub, Jaxpr):
                    yield from equations(sub)


def qr_operand_ranks(jaxpr: Jaxpr) -> list[int]:
    """The operand rank of every QR in ``jaxpr``: 2 for one matrix, more for a batch of them
    (a batched QR on XLA's CPU can deadlock its thread pool: docs/training.md)."""
    return [e.invars[0].aval.ndim for e in equations(jaxpr) if e.primitive.name in QR_PRIMITIVES]
