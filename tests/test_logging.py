"""RunLogger files (CSV with late keys, JSONL with non-finite values), TensorBoard, bar, plots."""

import csv
import io
import json
import logging as stdlib_logging

import jax.numpy as jnp
import numpy as np
import pytest

from dexjax import logging as dlog


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_csv_jsonl_new_keys_and_nonfinite(tmp_path, caplog):
    logger = dlog.RunLogger(tmp_path, tensorboard=False)
    logger.log(0, {"loss": 1.5, "count": np.int32(3)})
    logger.log(1, {"loss": jnp.float32(0.25), "count": 4})
    with caplog.at_level(stdlib_logging.WARNING, logger="dexjax.logging"):
        logger.log(2, {"loss": float("nan"), "return": jnp.array(-np.inf), "new": 2.0})
    logger.log(3, {"per_seed": np.array([1.0, 2.0])})
    logger.close()
    assert "non-finite" in caplog.text and "loss" in caplog.text

    rows = read_csv(tmp_path / "metrics.csv")
    assert list(rows[0]) == ["step", "loss", "count", "return", "new", "per_seed/0", "per_seed/1"]
    assert [r["step"] for r in rows] == ["0", "1", "2", "3"]
    assert rows[0]["count"] == "3" and rows[0]["new"] == ""
    assert float(rows[1]["loss"]) == 0.25
    assert rows[2]["loss"] == "nan" and rows[2]["return"] == "-inf" and rows[2]["new"] == "2.0"
    assert rows[3]["per_seed/1"] == "2.0"

    text = (tmp_path / "metrics.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text  # strict JSON
    hist = dlog.read_jsonl(tmp_path / "metrics.jsonl")
    assert len(hist) == 4 and hist == logger.history
    assert hist[2]["loss"] is None and hist[2]["_nonfinite"] == {"loss": "nan", "return": "-inf"}
    assert hist[0] == {"step": 0, "loss": 1.5, "count": 3}
    assert isinstance(hist[0]["count"], int)


def test_bad_metrics_rejected(tmp_path):
    logger = dlog.RunLogger(tmp_path, tensorboard=False)
    with pytest.raises(TypeError, match="name"):
        logger.log(0, {"name": "sac"})
    with pytest.raises(ValueError, match="reserved"):
        logger.log(0, {"step": 1})


def test_resume_keeps_rows_up_to_step(tmp_path):
    with dlog.RunLogger(tmp_path, tensorboard=False) as logger:
        for s in range(4):
            logger.log(s * 10, {"r": float(s)})
    # Resuming from the checkpoint at step 10 drops the rows logged after it.
    with dlog.RunLogger(tmp_path, tensorboard=False, resume_step=10) as logger:
        logger.log(20, {"r": 9.0, "extra": 1})
    hist = dlog.read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in hist] == [0, 10, 20] and hist[-1]["r"] == 9.0
    rows = read_csv(tmp_path / "metrics.csv")
    assert [r["step"] for r in rows] == ["0", "10", "20"] and rows[-1]["extra"] == "1"


def test_truncated_last_jsonl_line_skipped(tmp_path):
    path = tmp_path / "m.jsonl"
    path.write_text(json.dumps({"step": 0, "a": 1}) + "\n" + '{"step": 1, "a"')
    assert dlog.read_jsonl(path) == [{"step": 0, "a": 1}]


def test_tensorboard_and_progress(tmp_path):
    bar_out = io.StringIO()
    logger = dlog.RunLogger(tmp_path, tensorboard=True, progress_total=1000,
                            progress_file=bar_out)
    logger.log(0, {"return": 1.0, "bad": float("inf")})
    logger.progress(250, {"return": -3.14159})
    logger.progress(500, {"return": 2.0})
    logger.close()
    logger.close()  # idempotent
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    out = bar_out.getvalue()
    assert "500/1.00k" in out and "step/s" in out  # count, rate; ETA follows "<"
    assert "return=2" in out


def test_plot_learning_curve(tmp_path):
    history = [{"step": i, "return": float(i) ** 0.5, "loss": None if i == 2 else 1.0 / (i + 1)}
               for i in range(5)]
    path = dlog.plot_learning_curve(history, "step", ["return", "loss"], tmp_path / "p" / "c.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
