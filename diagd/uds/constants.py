"""UDS (ISO 14229-1) and OBD-II (SAE J1979) numbers the diagnostic server speaks: service IDs,
negative response codes and their names, sessions, and `Nrc`, the exception a service raises to
answer negatively."""

from __future__ import annotations

# -- service identifiers ------------------------------------------------------------------------
SID_DIAGNOSTIC_SESSION_CONTROL = 0x10
SID_ECU_RESET = 0x11
SID_CLEAR_DIAGNOSTIC_INFORMATION = 0x14
SID_READ_DTC_INFORMATION = 0x19
SID_READ_DATA_BY_IDENTIFIER = 0x22
SID_SECURITY_ACCESS = 0x27
SID_COMMUNICATION_CONTROL = 0x28
SID_WRITE_DATA_BY_IDENTIFIER = 0x2E
SID_ROUTINE_CONTROL = 0x31
SID_TESTER_PRESENT = 0x3E
SID_CONTROL_DTC_SETTING = 0x85
OBD_CURRENT_DATA = 0x01  # SAE J1979 modes share the SID byte with UDS (no overlap in use)
OBD_STORED_DTCS = 0x03
OBD_CLEAR_DTCS = 0x04
OBD_PENDING_DTCS = 0x07
NEGATIVE_RESPONSE = 0x7F
POSITIVE_OFFSET = 0x40

# Services whose second byte is a sub-function (bit 7 = suppressPosRspMsgIndicationBit).
SUBFUNCTION_SERVICES = frozenset(
    {
        SID_DIAGNOSTIC_SESSION_CONTROL,
        SID_ECU_RESET,
        SID_READ_DTC_INFORMATION,
        SID_SECURITY_ACCESS,
        SID_COMMUNICATION_CONTROL,
        SID_ROUTINE_CONTROL,
        SID_TESTER_PRESENT,
        SID_CONTROL_DTC_SETTING,
    }
)

# -- negative response codes (ISO 14229-1 Table A.1) --------------------------------------------
NRC_GENERAL_REJECT = 0x10
NRC_SERVICE_NOT_SUPPORTED = 0x11
NRC_SUBFUNCTION_NOT_SUPPORTED = 0x12
NRC_INCORRECT_MESSAGE_LENGTH = 0x13
NRC_RESPONSE_TOO_LONG = 0x14
NRC_CONDITIONS_NOT_CORRECT = 0x22
NRC_REQUEST_SEQUENCE_ERROR = 0x24
NRC_REQUEST_OUT_OF_RANGE = 0x31
NRC_SECURITY_ACCESS_DENIED = 0x33
NRC_INVALID_KEY = 0x35
NRC_EXCEEDED_NUMBER_OF_ATTEMPTS = 0x36
NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED = 0x37
NRC_GENERAL_PROGRAMMING_FAILURE = 0x72
NRC_RESPONSE_PENDING = 0x78
NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7E
NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION = 0x7F

NRC_NAMES: dict[int, str] = {
    NRC_GENERAL_REJECT: "generalReject",
    NRC_SERVICE_NOT_SUPPORTED: "serviceNotSupported",
    NRC_SUBFUNCTION_NOT_SUPPORTED: "subFunctionNotSupported",
    NRC_INCORRECT_MESSAGE_LENGTH: "incorrectMessageLengthOrInvalidFormat",
    NRC_RESPONSE_TOO_LONG: "responseTooLong",
    NRC_CONDITIONS_NOT_CORRECT: "conditionsNotCorrect",
    NRC_REQUEST_SEQUENCE_ERROR: "requestSequenceError",
    NRC_REQUEST_OUT_OF_RANGE: "requestOutOfRange",
    NRC_SECURITY_ACCESS_DENIED: "securityAccessDenied",
    NRC_INVALID_KEY: "invalidKey",
    NRC_EXCEEDED_NUMBER_OF_ATTEMPTS: "exceededNumberOfAttempts",
    NRC_REQUIRED_TIME_DELAY_NOT_EXPIRED: "requiredTimeDelayNotExpired",
    NRC_GENERAL_PROGRAMMING_FAILURE: "generalProgrammingFailure",
    NRC_RESPONSE_PENDING: "requestCorrectlyReceived-ResponsePending",
    NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION: "subFunctionNotSupportedInActiveSession",
    NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION: "serviceNotSupportedInActiveSession",
}

# ISO 14229-1 section 7.5: not sent for functionally addressed requests.
FUNCTIONAL_SUPPRESSED_NRCS = frozenset(
    {
        NRC_SERVICE_NOT_SUPPORTED,
        NRC_SUBFUNCTION_NOT_SUPPORTED,
        NRC_REQUEST_OUT_OF_RANGE,
        NRC_SUBFUNCTION_NOT_SUPPORTED_IN_ACTIVE_SESSION,
        NRC_SERVICE_NOT_SUPPORTED_IN_ACTIVE_SESSION,
    }
)

DEFAULT_SESSION = 0x01
PROGRAMMING_SESSION = 0x02
EXTENDED_SESSION = 0x03
SESSION_NAMES = {
    DEFAULT_SESSION: "default",
    PROGRAMMING_SESSION: "programming",
    EXTENDED_SESSION: "extended",
}


ISOTP_MAX_PAYLOAD = 4095  # classic ISO-TP: a larger response is NRC 0x14


class Nrc(Exception):
    """Raised inside a service to answer with a negative response.

    Control flow inside the handler, not an error for the user: it never leaves `UdsHandler`
    (so it is no ``DiagdError``)."""

    def __init__(self, code: int) -> None:
        super().__init__(f"NRC 0x{code:02X} {NRC_NAMES.get(code, '')}")
        self.code = code
