"""Zenoh security of the service: TLS, user/password authentication, access control.

The service runs with ``docs/security/service.json5`` and clients with ``client.json5`` /
``camera.json5``, rewritten only for paths and port, so the documented configuration is
the tested one. Certificates come from a throw-away CA made here with the ``openssl`` CLI.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh
from service_testing import (
    SIZE_HW,
    DetectionService,
    free_port,
    noise_image,
    wait_for,
    write_calibrations,
)

from spherefast_service.client import DetectorClient, DetectTimeoutError, ServiceUnreachableError
from spherefast_service.config import load_config
from spherefast_warp import SphereFast
from spherefast_warp.camera import load as load_camera

DOCS = Path(__file__).resolve().parents[1] / "docs" / "security"
USERS = {
    "camera-front": "front-camera-secret",
    "camera-rear": "rear-camera-secret",
    "client": "client-secret",
}
REAR_HW = (256, 288)

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def make_certificates(folder: Path) -> None:
    """A self-signed CA and a service certificate for localhost / 127.0.0.1 it signed."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    ca, key, csr, crt = (folder / n for n in ("ca.pem", "ca.key", "service.csr", "service.pem"))
    openssl(
        "req",
        "-x509",
        *ec,
        "-days",
        "2",
        "-subj",
        "/CN=spherefast test CA",
        "-keyout",
        str(key),
        "-out",
        str(ca),
    )
    openssl(
        "req",
        *ec,
        "-subj",
        "/CN=localhost",
        "-keyout",
        str(folder / "service.key"),
        "-out",
        str(csr),
    )
    ext = folder / "ext.cnf"
    ext.write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth\n"
    )
    openssl(
        "x509",
        "-req",
        "-in",
        str(csr),
        "-CA",
        str(ca),
        "-CAkey",
        str(key),
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        str(ext),
        "-out",
        str(crt),
    )


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """The service behind TLS + usrpwd + ACL, and a factory of client config files."""
    folder = tmp_path_factory.mktemp("sec")
    (folder / "tls").mkdir()
    make_certificates(folder / "tls")
    (folder / "other").mkdir()
    make_certificates(folder / "other")  # a CA the service's certificate is not from
    (folder / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = free_port()

    def render(name: str, **changes: str) -> Path:
        text = (DOCS / name).read_text().replace("/etc/spherefast/", f"{folder}/")
        text = text.replace("localhost:7447", f"localhost:{port}")
        for old, new in changes.items():
            text, n = re.subn(old, new, text)
            assert n, f"{old!r} not in {name}"
        out = folder / f"{name}.{len(list(folder.iterdir()))}.json5"
        out.write_text(text)
        return out

    calibs = write_calibrations(folder)
    cfg = load_config(
        cameras=[(k, str(v)) for k, v in calibs.items()],
        overrides={"device": "cpu", "zenoh.config_file": str(render("service.json5"))},
    )
    with DetectionService(cfg) as svc:
        yield svc, port, render, calibs


def connect(port: int, config: Path, **kwargs) -> DetectorClient:
    return DetectorClient(
        f"tls/localhost:{port}", mode="client", zenoh_config=str(config), **kwargs
    )


def test_authorised_client_detects_over_tls(secured):
    svc, port, render, calibs = secured
    img = noise_image(SIZE_HW, 1)
    want = SphereFast(load_camera(calibs["front"]), device="cpu").detect(img)
    with connect(port, render("client.json5")) as c:
        got = c.detect("front", img, timeout=10)
        assert len(got) == len(want.scores) > 0
        assert c.info("front")["camera"] == "front"
        assert c.services() == [svc.instance]


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({r'user: "client", password: "client-secret" ': ""}, "no credentials"),
        ({"client-secret": "guess"}, "wrong password"),
        ({r'user: "client"': 'user: "mallory"'}, "unknown user"),
        ({"/tls/ca.pem": "/other/ca.pem"}, "the service's certificate is from another CA"),
    ],
)
def test_client_without_valid_credentials_cannot_connect(secured, change, why):
    svc, port, render, _ = secured
    before = svc.pipelines["front"].stats().get("requests", 0)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        connect(port, render("client.json5", **change))
    assert svc.pipelines["front"].stats().get("requests", 0) == before, why


def test_plain_tcp_is_not_served(secured):
    _, port, _, _ = secured
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        DetectorClient(f"tcp/127.0.0.1:{port}", mode="client")


def test_client_cannot_query_a_camera_outside_its_policy(secured):
    svc, port, render, _ = secured
    frames_before = svc.pipelines["front"].stats().get("stream_frames", 0)
    with connect(port, render("client.json5")) as c:
        with pytest.raises(DetectTimeoutError) as denied:  # the query is dropped: no reply
            c.detect("rear", noise_image((256, 288), 0), timeout=1.0)
        # ... but the client does see that a service is there (its liveliness is allowed).
        assert not isinstance(denied.value, ServiceUnreachableError)
        # It may not publish frames either; its next (allowed) query follows the put on the
        # same link, so once that is answered the put was seen and dropped.
        c.publish("front", noise_image(SIZE_HW, 0))
        assert len(c.detect("front", noise_image(SIZE_HW, 2), timeout=10)) > 0
    assert svc.pipelines["rear"].stats().get("requests", 0) == 0
    assert svc.pipelines["front"].stats().get("stream_frames", 0) == frames_before


def camera_config(render, camera: str) -> Path:
    """``camera.json5`` (written for camera front) for ``camera``'s credential."""
    if camera == "front":
        return render("camera.json5")
    return render(
        "camera.json5",
        **{
            'user: "camera-front"': f'user: "camera-{camera}"',
            "front-camera-secret": f"{camera}-camera-secret",
        },
    )


def published_until_seen(cam: DetectorClient, pipe, camera: str, hw) -> int:
    """Routing of the service's subscription to a new session is asynchronous: publish
    until the first frame arrives."""

    def published() -> int:
        cam.publish(camera, noise_image(hw, 3))
        return pipe.stats().get("stream_frames", 0)

    return wait_for(published, timeout=10, what=f"a frame from camera {camera}")


@pytest.mark.parametrize(("camera", "other"), [("front", "rear"), ("rear", "front")])
def test_each_camera_credential_feeds_only_its_own_camera(secured, camera, other):
    """Issue 17 item 13: the documented ACL used to let the camera credential feed every
    camera; it is scoped per camera now."""
    svc, port, render, _ = secured
    hw = {"front": SIZE_HW, "rear": REAR_HW}
    mine, theirs = svc.pipelines[camera], svc.pipelines[other]
    with connect(port, camera_config(render, camera)) as cam:
        with pytest.raises(DetectTimeoutError):  # no queries at all, not even its own
            cam.detect(camera, noise_image(hw[camera], 0), timeout=1.0)
        theirs_before = theirs.stats().get("stream_frames", 0)
        cam.publish(other, noise_image(hw[other], 1))  # denied: dropped at the service
        assert published_until_seen(cam, mine, camera, hw[camera]) >= 1
        # Its own frames arrive on the same link after the denied one: that one is gone.
        assert theirs.stats().get("stream_frames", 0) == theirs_before


def test_camera_credential_may_replay_and_wait_for_its_own_results(secured, tmp_path):
    from test_mcap_fixtures import write_ros2

    from spherefast_service.replay import run_replay

    svc, port, render, _ = secured
    src = write_ros2(
        tmp_path / "front.mcap",
        [noise_image(SIZE_HW, s) for s in range(5)],
        topic="/front/image_raw",
    )
    conf = zenoh.Config.from_file(str(camera_config(render, "front")))
    with zenoh.open(conf) as session:
        summary = run_replay(
            str(src),
            session,
            rate=None,
            wait_s=10.0,
            wait_results=True,
            result_timeout_s=30.0,
            log=None,
        )
    assert summary.published == summary.answered == {"front": 5}
