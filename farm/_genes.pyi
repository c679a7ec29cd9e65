import numpy as np
import numpy.typing as npt

def first_bad_gene(
    joints: npt.NDArray[np.int64],
    values: npt.NDArray[np.float64],
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
) -> tuple[int, int]: ...
