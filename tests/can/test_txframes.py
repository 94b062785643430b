import math

from diagd.can.dbc import DTC_ID, RESIDUALS_ID, STATUS_ID, load_database
from diagd.can.txframes import TxEncoder


def test_dtc_frame_decodes_with_cantools():
    db = load_database()
    enc = TxEncoder(db)
    msg = enc.dtc(0x010600, 0x2F, "map_sensor", 0.93, 3, 127, timestamp=1.5)
    assert msg.arbitration_id == DTC_ID and msg.timestamp == 1.5
    d = db.decode_message(DTC_ID, msg.data)
    assert d["DTC"] == 0x010600 and d["DTCStatus"] == 0x2F
    assert d["FaultClass"] == "map_sensor"
    assert abs(d["Confidence"] - 93.0) <= 0.5
    assert d["OccurrenceCounter"] == 3 and d["FaultDetectionCounter"] == 127
    assert msg.data[:3] == bytes([0x01, 0x06, 0x00])  # 3-byte DTC, big-endian as on UDS


def test_residual_frame_clips_extremes_instead_of_raising():
    db = load_database()
    enc = TxEncoder(db)
    msg = enc.residuals((1e9, -0.1234, math.nan), 99.0)
    d = db.decode_message(RESIDUALS_ID, msg.data)
    assert d["ResSpeed"] == 32.767 and abs(d["ResPressure"] + 0.123) < 0.0011
    assert d["ResCombined"] == 65.535


def test_status_counters_wrap_and_saturate():
    db = load_database()
    enc = TxEncoder(db)
    msg = enc.status("running", 20, (1 << 20) + 5, 10**6, 7)
    d = db.decode_message(STATUS_ID, msg.data)
    assert d["DaemonState"] == "running" and d["ActiveDTCs"] == 15
    assert d["FramesAccepted"] == 5 and d["FramesRejected"] == 65535 and d["Samples"] == 7
