from typing import Any

from farm.wire import WireResult

def decoded_result(
    item: Any, n_steps: int | None, check_every: int | None, platform: str, signed: bool
) -> WireResult | None: ...
