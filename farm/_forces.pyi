import numpy as np
import numpy.typing as npt

def spline_coefficients(
    joints: npt.NDArray[np.int64],
    values: npt.NDArray[np.float64],
    n_joints: int,
    t_end: float,
    min_gap: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
def spline_values(
    coef_v: npt.NDArray[np.float64],
    seg: npt.NDArray[np.intp],
    u: npt.NDArray[np.float64],
    times: npt.NDArray[np.float64],
    t_end: float,
    n_joints: int,
) -> npt.NDArray[np.float64]: ...
def solve_time(
    coef_t: npt.NDArray[np.float64], t: npt.NDArray[np.float64], grid: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.float64]]: ...
