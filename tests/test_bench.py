"""``spherefast bench`` runs end to end on a tiny scene and reports every column."""

from __future__ import annotations

import json

from spherefast_warp.cli import main


def test_bench_cpu_writes_the_table_and_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SPHEREFAST_CACHE_DIR", "off")
    out = tmp_path / "b.json"
    rc = main(
        [
            "bench",
            "--device",
            "cpu",
            "--sizes",
            "320x240",
            "--no-real",
            "--repeat",
            "3",
            "--rings",
            "circle",
            "constant",
            "--n",
            "9",
            "--scene-dir",
            str(tmp_path),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "ours/OCV" in text and "320x240" in text
    rows = json.loads(out.read_text())["rows"]
    assert [r["layout"] for r in rows] == ["uniform", "affine"]
    assert all(r["detect_s"] > 0 and r["opencv_s"] > 0 for r in rows)
    assert rows[1]["lut_bytes_per_px"] == 12.0
    assert (tmp_path / "room_320x240.png").is_file()
