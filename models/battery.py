"""Li-ion pack: Chen & Rincón-Mora model (thesis §2.1, eq. 1–10), single pack and vectorised batch.

State (thesis eq. 1–4): x1 = SOC, x2 = voltage over R_ts||C_ts (short transient), x3 = voltage over
R_tl||C_tl (long transient); current i > 0 discharges:

    dx1/dt = −i / C_c,                    C_c = 3600 · C · f1 · f2          (eq. 1)
    dx2/dt = −x2 / (R_ts C_ts) + i / C_ts                                  (eq. 2)
    dx3/dt = −x3 / (R_tl C_tl) + i / C_tl                                  (eq. 3)
    y      = E_o(x1) − x2 − x3 − i · R_s(x1)                               (eq. 4)

with the SOC-dependent elements of eq. 5–10 (one function each, combined by ``cell_elements``) from
the 850 mAh polymer cell fit of Chen & Rincón-Mora (2006), scaled to the 6S 6.6 Ah pack as
docs/models.md ("Li-ion packs") says: voltages × 6, resistances × 6 · (0.85 / 6.6), capacitances
× (6.6 / 0.85) / 6 (the cell's time constants R·C are kept).

Discretisation (step k → k+1 of length Δ, current i_k held over the step — zero-order hold): the
elements are evaluated at the SOC at the start of the step and the two RC branches are updated
exactly, x ← a·x + (1 − a)·R·i with a = exp(−Δ / (R C)), which is unconditionally stable (any
Δ, any τ) and exact for a held current; SOC is integrated exactly (eq. 1 is linear in i, so its
exact step is the Coulomb count of eq. 82, ``models.coulomb``). The terminal voltage returned for
a step is eq. 4 at the end of the step.

End of discharge: the fitted capacitances turn negative just above 0 % SOC (C_ts at 0.50 %,
C_tl at 1.12 %), which would make the RC branches active (τ < 0, unbounded growth). Below
``SOC_C_FLOOR`` = 2 % both capacitances are held at their 2 % values (cell: 129 F and 954 F),
keeping τ > 0, while the resistances and E_o keep following their fits (R_tl rises from 0.05 Ω
to 6.65 Ω per cell near 0 %, which is what makes the terminal voltage collapse). SOC used in
the element fits is clipped to [0, 1]; the SOC state itself is not clipped (a pack driven past
0 % keeps the 0 % elements and the batch API stops at the cutoff anyway).

Cutoff: 3.0 V per cell × 6 = 18.0 V (the usual Li-ion/LiPo discharge cutoff, also the lower end
of the discharge curves that the 850 mAh cell was fitted on), or SOC ≤ 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from models.coulomb import capacity_coulombs, soc_after, soc_step

# --- Cell fit, Chen & Rincón-Mora (2006), docs/models.md "Li-ion packs"; thesis k1…k21 (eq. 5–10) --------
K1, K2, K3, K4, K5, K6 = 1.031, 35.0, 3.685, 0.2156, 0.1178, 0.3201  # E_o (eq. 9) [V]
K7, K8, K9 = 0.3208, 29.14, 0.04669  # R_ts (eq. 5) [Ω]
K10, K11, K12 = 6.603, 155.2, 0.04984  # R_tl (eq. 6) [Ω]
K13, K14, K15 = 752.9, 13.51, 703.6  # C_ts (eq. 7) [F]
K16, K17, K18 = 6056.0, 27.12, 4475.0  # C_tl (eq. 8) [F]
K19, K20, K21 = 0.1562, 24.37, 0.07446  # R_s (eq. 10) [Ω]
CELL_FIT_CAPACITY_AH = 0.85  # the fitted cell (docs/models.md)
CELLS_SERIES = 6  # thesis Table 4: 6 cells in series
PACK_CAPACITY_AH = 6.6  # thesis Table 4: 6600 mAh

SOC_C_FLOOR = 0.02  # capacitances held at their 2 % SOC value below it (see module docstring)
CUTOFF_V_PER_CELL = 3.0  # Li-ion discharge cutoff per cell (module docstring)

Soc = TypeVar("Soc", float, np.ndarray)
Exp = Callable[[Any], Any]


# --- element fits, one function per equation (cell values; floats or numpy arrays) ---------------------
# ``exp`` is math.exp for a float SOC (the per-step pack) and np.exp for arrays (the batch).
def r_ts(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Short-transient resistance R_ts(SOC) of the cell, thesis eq. 5 [Ω]."""
    return K7 * exp(-K8 * soc) + K9


def r_tl(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Long-transient resistance R_tl(SOC) of the cell, thesis eq. 6 [Ω]."""
    return K10 * exp(-K11 * soc) + K12


def c_ts(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Short-transient capacitance C_ts(SOC) of the cell, thesis eq. 7 [F]."""
    return -K13 * exp(-K14 * soc) + K15


def c_tl(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Long-transient capacitance C_tl(SOC) of the cell, thesis eq. 8 [F]."""
    return -K16 * exp(-K17 * soc) + K18


def e_o(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Open-circuit voltage E_o(SOC) of the cell, thesis eq. 9 [V]."""
    return -K1 * exp(-K2 * soc) + K3 + K4 * soc - K5 * soc * soc + K6 * soc * soc * soc


def r_s(soc: Soc, exp: Exp = np.exp) -> Soc:
    """Series resistance R_s(SOC) of the cell, thesis eq. 10 [Ω]."""
    return K19 * exp(-K20 * soc) + K21


def de_o_dsoc(soc: Soc, exp: Exp = np.exp) -> Soc:
    """dE_o/dSOC of the cell, the derivative of eq. 9 [V per unit SOC] (the collapse EKF's Jacobian)."""
    return K1 * K2 * exp(-K2 * soc) + K4 - 2.0 * K5 * soc + 3.0 * K6 * soc * soc


def dr_s_dsoc(soc: Soc, exp: Exp = np.exp) -> Soc:
    """dR_s/dSOC of the cell, the derivative of eq. 10 [Ω per unit SOC]."""
    return -K19 * K20 * exp(-K20 * soc)


def cell_elements(soc: Soc) -> tuple[Soc, Soc, Soc, Soc, Soc, Soc]:
    """(E_o, R_s, R_ts, C_ts, R_tl, C_tl) of the cell at ``soc`` (thesis eq. 5–10).

    SOC is clipped to [0, 1] and the capacitances use max(SOC, ``SOC_C_FLOOR``) (module docstring).
    A float gives floats (math.exp, the per-step pack), a numpy array gives arrays (the batch).
    """
    if isinstance(soc, np.ndarray):
        s = np.clip(soc, 0.0, 1.0)
        sc = np.maximum(s, SOC_C_FLOOR)
        exp: Exp = np.exp
    else:
        s = min(max(float(soc), 0.0), 1.0)
        sc = s if s > SOC_C_FLOOR else SOC_C_FLOOR
        exp = math.exp
    return e_o(s, exp), r_s(s, exp), r_ts(s, exp), c_ts(sc, exp), r_tl(s, exp), c_tl(sc, exp)


def rc_step(x: float, r: float, c: float, current_a: float, dt: float) -> float:
    """One exact step of an RC branch, thesis eq. 2 (R_ts, C_ts) or eq. 3 (R_tl, C_tl), current held.

    dx/dt = −x/(R·C) + i/C  ⇒  x(Δ) = a·x + (1 − a)·R·i,  a = exp(−Δ/(R·C)).
    """
    a = math.exp(-dt / (r * c))
    return a * x + (1.0 - a) * r * current_a


def rc_steps(x0: np.ndarray, r: np.ndarray, c: np.ndarray, current_a: np.ndarray, dt: float) -> np.ndarray:
    """:func:`rc_step` repeated over a block [rows, T] in closed form (eq. 2 or 3, no loop over time).

    x_{k+1} = a_k·x_k + u_k with a_k = exp(−Δ/(R_k·C_k)), u_k = (1 − a_k)·R_k·i_k is solved as
    x_k = G_k·(x_0 + Σ_{j≤k} u_j / G_j), G_k = Π_{j≤k} a_j = exp(Σ −Δ/τ_j); returns x after each step.
    Blocks must be short enough that G neither under- nor overflows (τ ≥ ~20 s: a few hundred steps).
    """
    nd = r * c
    np.divide(-dt, nd, out=nd)
    g = np.cumsum(nd, axis=1)
    np.exp(g, out=g)
    ginv = np.divide(1.0, g)
    u = np.empty_like(g)  # u_k / G_k, built in place: a_k = G_k / G_{k−1}
    u[:, 0] = 1.0 - g[:, 0]
    np.multiply(g[:, 1:], ginv[:, :-1], out=u[:, 1:])
    np.subtract(1.0, u[:, 1:], out=u[:, 1:])
    u *= r
    u *= current_a
    u *= ginv
    x = np.cumsum(u, axis=1)
    x += x0
    x *= g
    return x


def terminal_voltage(eo: Soc, rs: Soc, x2: Soc, x3: Soc, current_a: Soc) -> Soc:
    """Output of the pack, thesis eq. 4: y = E_o − x2 − x3 − i·R_s (floats or arrays) [V]."""
    return eo - x2 - x3 - current_a * rs


def cell_ocv(soc: float) -> float:
    """E_o(SOC) of the cell, eq. 9, SOC clipped to [0, 1] [V]."""
    return e_o(min(max(soc, 0.0), 1.0), math.exp)


class PackParams(BaseModel):
    """Pack description (thesis Table 4) plus the factors used for faults and spread."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    capacity_ah: float = Field(default=PACK_CAPACITY_AH, gt=0.0, le=1000.0, description="rated capacity C (Table 4)")
    cells_series: int = Field(default=CELLS_SERIES, ge=1, le=100, description="6S pack (Table 4)")
    f1: float = Field(default=1.0, gt=0.0, le=2.0, description="cycle-number capacity factor (eq. 1)")
    f2: float = Field(default=1.0, gt=0.0, le=2.0, description="temperature capacity factor (eq. 1)")
    capacity_fade: float = Field(default=0.0, ge=0.0, lt=1.0, description="fault: fraction of capacity lost")
    resistance_scale: float = Field(default=1.0, gt=0.0, le=100.0, description="fault/spread: × R_s, R_ts, R_tl")
    capacitance_scale: float = Field(default=1.0, gt=0.0, le=100.0, description="spread: × C_ts, C_tl")
    ocv_scale: float = Field(default=1.0, gt=0.5, le=1.5, description="spread: × E_o")

    @property
    def capacity_as(self) -> float:
        """C_c of eq. 1 in A·s: 3600 · C · f1 · f2, reduced by the capacity-fade fault."""
        return capacity_coulombs(self.capacity_ah, self.f1, self.f2) * (1.0 - self.capacity_fade)

    @property
    def v_scale(self) -> float:
        """Cell → pack voltage factor: × n_s (docs/models.md), times the spread factor."""
        return self.cells_series * self.ocv_scale

    @property
    def r_scale(self) -> float:
        """Cell → pack resistance factor: × n_s · (0.85 / C) (docs/models.md), times the fault factor."""
        return self.cells_series * (CELL_FIT_CAPACITY_AH / self.capacity_ah) * self.resistance_scale

    @property
    def c_scale(self) -> float:
        """Cell → pack capacitance factor: × (C / 0.85) / n_s (docs/models.md), times the spread factor."""
        return (self.capacity_ah / CELL_FIT_CAPACITY_AH) / self.cells_series * self.capacitance_scale

    @property
    def cutoff_v(self) -> float:
        return CUTOFF_V_PER_CELL * self.cells_series


DEFAULT_PACK = PackParams()
CUTOFF_V = DEFAULT_PACK.cutoff_v  # 18.0 V for the 6S pack


# --- quasi-static pack voltage (the power manager's voltage model) -----------------------------------
def quasi_static_voltage(soc: float, current_a: float, params: PackParams = DEFAULT_PACK) -> float:
    """Pack terminal voltage with the RC branches at rest, eq. 4 with x2 = x3 = 0: E_o − i·R_s [V]."""
    eo, rs, *_ = cell_elements(soc)
    return terminal_voltage(params.v_scale * eo, params.r_scale * rs, 0.0, 0.0, current_a)


def soc_from_voltage(voltage: float, current_a: float, params: PackParams = DEFAULT_PACK) -> float:
    """SOC whose quasi-static terminal voltage (eq. 4 at rest) is ``voltage`` at ``current_a`` (bisection).

    The curve is monotone in SOC (E_o rises, R_s falls), so bisection is exact to 1e-6. The RC
    branches (eq. 2–3) are ignored: the estimate is good for a pack at rest or under a steady load
    and is meant for when no saved SOC exists.
    """
    lo, hi = 0.0, 1.0
    if voltage <= quasi_static_voltage(lo, current_a, params):
        return 0.0
    if voltage >= quasi_static_voltage(hi, current_a, params):
        return 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if quasi_static_voltage(mid, current_a, params) < voltage:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class LiIonPack:
    """One pack, stepped at a fixed or variable Δ. Scalar math only (cheap for the bus solver).

    The pack-level elements are cached at the present SOC (``_refresh``): the values that give the
    output after one step (eq. 4 at the end) are those the RC branches use in the next one.
    """

    __slots__ = ("params", "_soc", "x2", "x3", "_eo", "_rs", "_rts", "_cts", "_rtl", "_ctl",
                 "_vs", "_rsc", "_csc", "_cc", "last_current")

    def __init__(self, params: PackParams = DEFAULT_PACK, soc0: float = 1.0) -> None:
        if not (0.0 <= soc0 <= 1.0) or not math.isfinite(soc0):
            raise ValueError(f"LiIonPack: soc0 must be in [0, 1] (got {soc0!r})")
        self.params = params
        self._soc = float(soc0)
        self.x2 = 0.0  # V over R_ts||C_ts (eq. 2), pack level
        self.x3 = 0.0  # V over R_tl||C_tl (eq. 3), pack level
        self.last_current = 0.0
        self._apply_params()
        self._refresh()

    # -- parameters / state -----------------------------------------------------------------------------
    def _apply_params(self) -> None:
        p = self.params
        self._vs, self._rsc, self._csc, self._cc = p.v_scale, p.r_scale, p.c_scale, p.capacity_as

    def set_params(self, params: PackParams) -> None:
        """Change the pack parameters keeping the state (fault injection: capacity fade, R rise)."""
        self.params = params
        self._apply_params()
        self._refresh()

    def reset(self, soc: float = 1.0) -> None:
        """A rested pack at ``soc`` (RC branches discharged)."""
        if not (0.0 <= soc <= 1.0):
            raise ValueError(f"LiIonPack.reset: soc must be in [0, 1] (got {soc!r})")
        self._soc, self.x2, self.x3, self.last_current = float(soc), 0.0, 0.0, 0.0
        self._refresh()

    def _refresh(self) -> None:
        eo, rs, rts, cts, rtl, ctl = cell_elements(self._soc)
        rsc, csc = self._rsc, self._csc
        self._eo = self._vs * eo
        self._rs = rsc * rs
        self._rts, self._cts, self._rtl, self._ctl = rsc * rts, csc * cts, rsc * rtl, csc * ctl

    @property
    def soc(self) -> float:
        """x1 clipped to [0, 1]."""
        return min(max(self._soc, 0.0), 1.0)

    @property
    def soc_raw(self) -> float:
        """x1 as integrated (may fall below 0 if the pack is driven past empty)."""
        return self._soc

    @property
    def capacity_as(self) -> float:
        return self._cc

    # -- outputs ----------------------------------------------------------------------------------------
    def ocv(self) -> float:
        """Open-circuit voltage E_o(SOC) of the pack (eq. 9 × scaling) [V]."""
        return self._eo

    def emf(self) -> float:
        """Thevenin source voltage with the RC branches held: E_o − x2 − x3 [V]."""
        return self._eo - self.x2 - self.x3

    def internal_resistance(self) -> float:
        """R_s(SOC) of the pack [Ω] (the instantaneous resistance seen by a current step)."""
        return self._rs

    def dvdi(self) -> float:
        """∂y/∂i with the RC voltages held: −R_s [V/A]."""
        return -self._rs

    def terminal_voltage(self, current_a: float) -> float:
        """Eq. 4 for a trial current with SOC and RC voltages held (for the bus solver) [V]."""
        return terminal_voltage(self._eo, self._rs, self.x2, self.x3, current_a)

    def current_for_voltage(self, voltage_v: float) -> float:
        """Inverse of :meth:`terminal_voltage`: the current the pack delivers at terminal voltage V [A]."""
        return (self._eo - self.x2 - self.x3 - voltage_v) / self._rs

    # -- dynamics ---------------------------------------------------------------------------------------
    def step(self, current_a: float, dt: float) -> float:
        """Advance by ``dt`` s with ``current_a`` held (> 0 discharges); returns the terminal voltage (eq. 4).

        Eq. 2–3 exactly for a held current (``rc_step``), eq. 1 / 82 for SOC, eq. 4 for the output.
        """
        self.x2 = rc_step(self.x2, self._rts, self._cts, current_a, dt)  # eq. 2
        self.x3 = rc_step(self.x3, self._rtl, self._ctl, current_a, dt)  # eq. 3
        self._soc = soc_step(self._soc, current_a, dt, self._cc)  # eq. 1 / 82
        self.last_current = current_a
        self._refresh()
        return terminal_voltage(self._eo, self._rs, self.x2, self.x3, current_a)  # eq. 4


# --- vectorised batch ----------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Outcome of :func:`discharge_batch` (per profile)."""

    end_step: np.ndarray  # int64 [P]: steps run (the last one is the first below cutoff, if reached)
    reached_cutoff: np.ndarray  # bool [P]
    voltages: list[np.ndarray] | None  # per profile, terminal voltage after each step (None if not recorded)
    socs: list[np.ndarray] | None  # per profile, SOC after each step

    def runtime_s(self, dt: float) -> np.ndarray:
        return self.end_step * dt


ChunkCallback = Callable[[np.ndarray, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]


def _as_param_arrays(params: PackParams | Sequence[PackParams], n: int) -> dict[str, np.ndarray]:
    plist = [params] * n if isinstance(params, PackParams) else list(params)
    if len(plist) != n:
        raise ValueError(f"discharge_batch: {len(plist)} PackParams for {n} profiles")
    return {
        "vs": np.array([p.v_scale for p in plist]),
        "rsc": np.array([p.r_scale for p in plist]),
        "csc": np.array([p.c_scale for p in plist]),
        "cc": np.array([p.capacity_as for p in plist]),
        "cut": np.array([p.cutoff_v for p in plist]),
    }


def _chunks(currents: np.ndarray | Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    if isinstance(currents, np.ndarray):
        yield currents
    else:
        yield from currents


def discharge_batch(
    currents: np.ndarray | Iterable[np.ndarray],
    dt: float,
    params: PackParams | Sequence[PackParams] = DEFAULT_PACK,
    soc0: float | np.ndarray = 1.0,
    *,
    cutoff_v: float | None = None,
    record: bool = True,
    on_chunk: ChunkCallback | None = None,
    block_steps: int = 256,
    max_steps: int | None = None,
) -> BatchResult:
    """Discharge P packs under P current profiles at once until each reaches cutoff (or the input ends).

    ``currents``: an array [P, steps] or an iterable of chunks [P, steps_i] (a generator may be
    endless: iteration stops when every profile has reached cutoff). Each sample is the current
    held over one step of ``dt`` (integrate faster loads to their average over the step first).
    ``params``: one PackParams for all or one per profile; ``soc0``: scalar or [P].
    ``cutoff_v``: override of each pack's cutoff (default 3.0 V/cell); a profile also ends at SOC ≤ 0.

    The recursion is exactly :meth:`LiIonPack.step` per profile; it is evaluated per block of
    ``block_steps`` samples without a Python loop over time: SOC by cumulative sum, the elements
    vectorised, and each RC branch's time-varying linear recursion x_{k+1} = a_k x_k + u_k in
    closed form x_k = G_k (x_0 + Σ_{j≤k} u_j / G_j), G_k = Π_{j≤k} a_j = exp(Σ −Δ/τ_j). Blocks are
    short enough (τ ≥ ~20 s ≫ block length · Δ / 700) that G never under/overflows; 256 samples
    keep the temporaries in cache (benchmarks/sim_batch.py measures the cost per profile-step).

    ``on_chunk(rows, start_step, i, v, soc, n_valid)`` is called for every processed block with the
    profile indices still running, the block's first step index, the currents, voltages and SOCs
    [rows, T] (blocks start at multiples of ``block_steps`` within each input chunk)
    and the number of valid samples per row (the rest is past cutoff). With ``record=False`` no
    traces are kept (use the callback for long grids). ``max_steps`` bounds the run (an endless
    generator whose load never empties a pack would otherwise never return).
    """
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"discharge_batch: dt must be > 0 (got {dt!r})")
    it = _chunks(currents)
    first = next(it, None)
    if first is None:
        raise ValueError("discharge_batch: no current samples")
    first = np.asarray(first, dtype=np.float64)
    if first.ndim != 2:
        raise ValueError(f"discharge_batch: currents must be [profiles, steps] (got shape {first.shape})")
    n = first.shape[0]
    pa = _as_param_arrays(params, n)
    if cutoff_v is not None:
        pa["cut"] = np.full(n, float(cutoff_v))
    soc = np.broadcast_to(np.asarray(soc0, dtype=np.float64), (n,)).copy()
    x2 = np.zeros(n)
    x3 = np.zeros(n)
    end = np.zeros(n, dtype=np.int64)
    done = np.zeros(n, dtype=bool)
    vparts: list[list[np.ndarray]] = [[] for _ in range(n)] if record else []
    sparts: list[list[np.ndarray]] = [[] for _ in range(n)] if record else []
    step0 = 0

    def process(block: np.ndarray, rows: np.ndarray, start: int) -> None:
        i = block  # [R, T] currents of the running rows
        T = i.shape[1]
        vs, rsc, csc, cc, cut = (pa[k][rows, None] for k in ("vs", "rsc", "csc", "cc", "cut"))
        s0 = soc[rows, None]
        soc_end = soc_after(s0, np.cumsum(i, axis=1) * dt, cc)  # eq. 82 (eq. 1 exactly, held currents)
        # elements at [SOC before step 0, SOC after each step]: the RC branches use the SOC at the
        # start of each step, the output (eq. 4) the SOC at its end — as LiIonPack.step
        eo_c, rs_c, rts_c, cts_c, rtl_c, ctl_c = cell_elements(np.concatenate((s0, soc_end), axis=1))
        rts = rsc * rts_c[:, :-1]
        cts = csc * cts_c[:, :-1]
        rtl = rsc * rtl_c[:, :-1]
        ctl = csc * ctl_c[:, :-1]
        x2_blk = rc_steps(x2[rows, None], rts, cts, i, dt)  # eq. 2
        x3_blk = rc_steps(x3[rows, None], rtl, ctl, i, dt)  # eq. 3
        v = terminal_voltage(vs * eo_c[:, 1:], rsc * rs_c[:, 1:], x2_blk, x3_blk, i)  # eq. 4 after each step
        stop = (v < cut) | (soc_end <= 0.0)
        hit = stop.any(axis=1)
        first_hit = np.where(hit, stop.argmax(axis=1), T - 1)
        n_valid = first_hit + 1
        # state at the end of the block (only rows that keep running use it)
        soc[rows] = soc_end[:, -1]
        x2[rows] = x2_blk[:, -1]
        x3[rows] = x3_blk[:, -1]
        end[rows] = start + n_valid
        done[rows[hit]] = True
        if record:
            for j, r_ in enumerate(rows):
                vparts[r_].append(v[j, : n_valid[j]].copy())
                sparts[r_].append(soc_end[j, : n_valid[j]].copy())
        if on_chunk is not None:
            on_chunk(rows, start, i, v, soc_end, n_valid)

    chunk: np.ndarray | None = first
    while chunk is not None:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] != n:
            raise ValueError(f"discharge_batch: chunk of shape {chunk.shape}, expected ({n}, steps)")
        if not np.isfinite(chunk).all():
            raise ValueError(f"discharge_batch: non-finite current in the chunk starting at step {step0}")
        if max_steps is not None:
            chunk = chunk[:, : max(0, max_steps - step0)]
        for b in range(0, chunk.shape[1], block_steps):
            rows = np.flatnonzero(~done)
            if rows.size == 0:
                break
            blk = chunk[rows, b : b + block_steps]
            process(blk, rows, step0 + b)
        step0 += chunk.shape[1]
        if done.all() or (max_steps is not None and step0 >= max_steps):
            break
        chunk = next(it, None)
    return BatchResult(
        end_step=end,
        reached_cutoff=done.copy(),
        voltages=[np.concatenate(p) if p else np.empty(0) for p in vparts] if record else None,
        socs=[np.concatenate(p) if p else np.empty(0) for p in sparts] if record else None,
    )
