"""The calibration methods by name: what each is called, how it is drawn, its solvers and the
relative cost of its fits. A new method is one entry here and its fit in :mod:`.methods` (or,
fitted over windows of periods like RSM, in :mod:`.fitting`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """``solvers``: the first is the default; ``cost``: relative time of a fit (the fit
    benchmark), to start the longest jobs first; ``windowed``: fitted over windows of periods
    jointly; ``colour``: its colour in every figure."""

    name: str
    label: str
    title: str
    solvers: tuple[str, ...]
    cost: float
    colour: str
    windowed: bool = False

    @property
    def default_solver(self) -> str:
        return self.solvers[0]


REGISTRY: dict[str, Method] = {
    m.name: m
    for m in (
        Method("mfm", "MFM", "one factor per period", ("closed-form",), 0.01, "C0"),
        Method("ssm", "SSM", "least squares per edge", ("clarabel", "cvxpy", "lsq"), 1.0, "C1"),
        Method(
            "asm",
            "ASM",
            "least absolute error per edge",
            ("highs", "highs-ds", "highs-ipm", "cvxpy"),
            0.3,
            "C2",
        ),
        Method(
            "rsm", "RSM", "regularised, over windows of periods", ("clarabel",), 2.5, "C3", True
        ),
    )
}
METHODS = tuple(REGISTRY)
SOLVERS = {name: m.solvers for name, m in REGISTRY.items()}
DEFAULT_SOLVER = {name: m.default_solver for name, m in REGISTRY.items()}
