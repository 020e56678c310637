"""``spherefast-service serve`` as a subprocess: ready, serving, SIGTERM -> clean exit."""

from __future__ import annotations

import queue
import shutil
import signal
import subprocess
import sys
import threading

import pytest
from mcap.reader import make_reader
from service_testing import SIZE_HW, client, endpoint, free_port, noise_image, write_calibrations

from spherefast_service.codec.messages import decode_keypoints_proto


def serve_command() -> list[str]:
    exe = shutil.which(
        "spherefast-service", path=str(__import__("pathlib").Path(sys.executable).parent)
    )
    return [exe] if exe else [sys.executable, "-m", "spherefast_service.cli"]


def start(args: list[str]) -> tuple[subprocess.Popen, queue.Queue]:
    proc = subprocess.Popen(
        [*serve_command(), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return proc, lines


def wait_ready(proc: subprocess.Popen, lines: queue.Queue, timeout: float = 60) -> list[str]:
    seen = []
    while True:
        line = lines.get(timeout=timeout)
        if line is None:
            pytest.fail(f"service exited with {proc.wait()} before ready:\n{''.join(seen)}")
        seen.append(line)
        if line.strip() == "ready":
            return seen


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_records_and_exits_cleanly_on_signal(tmp_path, sig):
    calibs = write_calibrations(tmp_path)
    port = free_port()
    out = tmp_path / "out.mcap"
    proc, lines = start(
        [
            "serve",
            "--camera",
            f"front={calibs['front']}",
            "--listen",
            endpoint(port),
            "--multicast-scouting",
            "off",
            "--device",
            "cpu",
            "--record",
            str(out),
            "--record-frames",
        ]
    )
    try:
        wait_ready(proc, lines)
        with client(port) as c:
            sequences = [
                c.detect("front", noise_image(SIZE_HW, s), sequence=s, timeout=30).sequence
                for s in range(3)
            ]
        assert sequences == [0, 1, 2]
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(out, "rb") as fh:  # the seeking reader needs the footer: finalised
        reader = make_reader(fh)
        topics = [
            (
                ch.topic,
                decode_keypoints_proto(m.data).sequence if ch.topic.endswith("keypoints") else None,
            )
            for _, ch, m in reader.iter_messages()
        ]
        summary = reader.get_summary()
    assert [s for t, s in topics if t == "front/keypoints"] == [0, 1, 2]
    assert sum(t == "front/annotations" for t, _ in topics) == 3
    assert sum(t == "front" for t, _ in topics) == 3
    assert summary is not None and summary.statistics.message_count == 9


def test_the_client_and_replay_load_neither_warp_nor_the_detector():
    code = (
        "import sys, spherefast_service.client, spherefast_service.replay\n"
        "print(sorted(m for m in ('warp', 'spherefast_warp', 'spherefast_service.node') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_only_the_chosen_subcommand_module_is_imported():
    code = (
        "import sys\n"
        "from spherefast_service.cli import main\n"
        "try:\n"
        "    main(['replay', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted(m for m in ('spherefast_service.process', 'spherefast_service.bench', 'spherefast_service.node',"
        " 'spherefast_service.replay') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "--max-rate" in out.stdout  # replay's own flags
    assert out.stdout.strip().splitlines()[-1] == "['spherefast_service.replay']"
