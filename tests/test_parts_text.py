"""A part's JSON is encoded once: the spliced digest field gives exactly json_text of the whole record."""

from __future__ import annotations

import hashlib
import json

from piezoctl.io.parts import SUMMARY_DIGEST, _summary_digest, _with_digest, json_text


def test_spliced_digest_is_the_full_encoding_and_verifies():
    record = {"key": "0123456789abcdef", "controller": "proposed", "omega_rad_s": 30.0, "point": [["kp", 3000.0]],
              "status": "ok", "reason": "µ, ω and ±: not ASCII", "mae_um": 0.0731, "rmse_um": float("nan"),
              "u_min_v": -0.25, "traces": False, "nested": {"a": [1, 2, {"b": None}]}, "h5_sha256": "ab" * 32}
    text = _with_digest(record)
    assert list(record)[-1] == SUMMARY_DIGEST
    assert text == json_text(record)  # byte for byte what encoding the record whole gives
    read = json.loads(text)
    assert read[SUMMARY_DIGEST] == _summary_digest(read)  # what PartStore.done checks
    body = {k: v for k, v in record.items() if k != SUMMARY_DIGEST}
    assert read[SUMMARY_DIGEST] == hashlib.sha256(json_text(body).encode()).hexdigest()
    assert _with_digest(dict(record)) == text  # a stale digest field is replaced, not kept
