from diagd.can.dbc import ACTUATION_ID, AIRPATH_ID, dbc_sha256, e2e_profiles, load_database


def test_dbc_loads_with_contract_names_and_ids():
    db = load_database()
    ap = db.get_message_by_name("ECM_AirPath")
    act = db.get_message_by_name("ECM_Actuation")
    assert ap.frame_id == AIRPATH_ID and act.frame_id == ACTUATION_ID
    assert {s.name for s in ap.signals} >= {
        "ManifoldPressure",
        "ManifoldTemperature",
        "EngineSpeed",
        "CRC",
        "AliveCounter",
    }
    assert {s.name for s in act.signals} >= {"ThrottleAngle", "FuelMassFlow", "CRC", "AliveCounter"}
    assert ap.length == act.length == 8


def test_e2e_data_ids_from_dbc_and_tamper_detected():
    prof = e2e_profiles(load_database())
    assert prof[AIRPATH_ID].data_id == 0x11 and prof[ACTUATION_ID].data_id == 0x12
    p = prof[AIRPATH_ID]
    frame = p.protect(bytes(8), counter=5)
    assert p.check(frame) and p.counter(frame) == 5
    bad = bytearray(frame)
    bad[3] ^= 0x01
    assert not p.check(bad)
    assert not prof[ACTUATION_ID].check(frame)  # other data ID


def test_resolution_finer_than_0_1_percent_of_typical():
    db = load_database()
    typical = {
        "ManifoldPressure": 50.0,
        "ManifoldTemperature": 30.0,
        "EngineSpeed": 3000.0,
        "ThrottleAngle": 20.0,
        "FuelMassFlow": 0.8,
    }
    for msg in (db.get_message_by_name("ECM_AirPath"), db.get_message_by_name("ECM_Actuation")):
        for sig in msg.signals:
            if sig.name in typical:
                assert sig.scale < 0.001 * typical[sig.name], sig.name


def test_hash_is_stable_hex():
    h = dbc_sha256()
    assert len(h) == 64 and h == dbc_sha256()


def test_docs_frame_table_matches_the_dbc():
    from pathlib import Path

    from diagd.can.dbc import frame_table_markdown

    text = (Path(__file__).resolve().parents[2] / "docs" / "frames.md").read_text()
    table = text.split("<!-- frame-table:begin -->\n")[1].split("<!-- frame-table:end -->")[0]
    assert table == frame_table_markdown(), "regenerate with: python -m diagd.can.dbc"
