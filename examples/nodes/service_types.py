"""The service types the example service nodes use, and how a request is numbered."""

from typing import Any

from std_srvs.srv import SetBool, Trigger
from test_msgs.srv import BasicTypes

SERVICE_TYPES: dict[str, Any] = {"basic": BasicTypes, "setbool": SetBool, "trigger": Trigger}


def make_request(kind: str, n: int) -> Any:
    """The n-th request a client sends: BasicTypes carries n, SetBool its parity."""
    request = SERVICE_TYPES[kind].Request()
    if kind == "basic":
        request.int32_value = n
    elif kind == "setbool":
        request.data = n % 2 == 0
    return request


def request_number(request: Any) -> int:
    """The n a request carries (0 for types that carry none)."""
    return int(getattr(request, "int32_value", 0))
