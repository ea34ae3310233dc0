"""Type stub of the C extension sim._plant (sim/_plant.c): the plant kernel."""

from typing import Any

CFG_HEAD: int
COEF_LEN: int
MAT_ROW: int

class PlantState:
    """The plant's stepped state (base of sim.plant.Plant) and its kernel."""

    t: float
    th1: float
    w1: float
    th2: float
    w2: float
    gap: float
    torque: float
    contact_torque: float
    stuck1: bool
    stuck2: bool

    def _kbind(self, cfg: Any, coef: Any, mats: Any, /) -> None: ...
    def _krun(self, x: list[complex], q: Any, dt: float, n: int, ring: bool,
              acc: Any = None, inputs: Any = None, enc: Any = None, /) -> int: ...
    def _kgrid(self, x: list[complex], q: Any, ring: bool, t0: float, rate: float, j: int,
               m: int, per: int, pending: bool, max_dt: float, out_t: Any, out_th: Any,
               out_thb: Any, /) -> tuple[int, bool, float]: ...
    def _kloop(self, x: list[complex], q: Any, law: Any, run: Any, forces: Any, ref: Any,
               io: Any, log_i: Any, log_u: Any, trace: Any, i_end: int, /) -> int: ...
    @staticmethod
    def _ltick(law: Any, e: float, theta: float, dref: float, extra: float, /) -> float: ...

def _cexp(re: float, im: float, /) -> tuple[float, float]: ...
def ramp_run(state: PlantState, x: list[complex], qs: Any, dts: Any, ring: bool, enc: Any,
             tout: Any, /) -> int: ...
