import numpy as np
import numpy.typing as npt

def packed_values(rows: npt.NDArray[np.float64], quanta: npt.NDArray[np.float64], order: int) -> bytes: ...
