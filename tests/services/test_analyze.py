"""`slipgrip analyze`: one JSON line on good input, exit 2 with one line on each bad input."""

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from common.physics import Finger, contact_radius_m, displacement_m
from common.render import render_contact
from services.analyze import main

PPM = 3500.0


@pytest.fixture
def images(tmp_path):
    finger = Finger()
    f_g, mu, phi = 1.0, 0.5, 0.5
    a_px = contact_radius_m(f_g, finger) * PPM
    delta_px = displacement_m(phi, mu, f_g, finger) * PPM
    neutral = render_contact(radius_px=a_px, noise_sigma=0.0, rng=1)
    loaded = render_contact(radius_px=a_px, offset_px=(0.0, delta_px), rng=2)
    paths = {}
    for name, img in {"neutral": neutral, "loaded": loaded}.items():
        paths[name] = tmp_path / f"{name}.png"
        cv2.imwrite(str(paths[name]), img)
    paths["f_l"] = phi * mu * f_g
    return paths


def _run(argv):
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "analyze", *argv], capture_output=True, text=True, timeout=60
    )


def test_measures_and_prints_one_json_line(images):
    r = _run([str(images["loaded"]), "--template", str(images["neutral"]), "--force-n", f"0,{images['f_l']},-1"])
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    for key in ("area_px", "contact_radius_px", "contact_radius_m", "dot_px", "eccentricity",
                "displacement_m", "alpha", "phi", "valid", "reason"):
        assert key in out
    assert out["valid"] is True and out["reason"] is None
    assert out["phi"] == pytest.approx(0.5, abs=0.03)
    assert out["eccentricity"][1] > 0 and abs(out["eccentricity"][0]) < 0.01


def test_invalid_estimate_still_exits_0(images, capsys):
    code = main([str(images["loaded"]), "--template", str(images["neutral"]), "--force-n", "0,0,-1"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["valid"] is False and out["reason"] == "tangential_force_below_floor"
    assert out["phi"] is None


def _write(tmp_path, name, img):
    p = tmp_path / name
    cv2.imwrite(str(p), img)
    return str(p)


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("missing", "no such file"),
        ("not_image", "not an image"),
        ("no_contact", "no_contact"),
        ("border", "contact_at_border"),
        ("no_dot", "no_dot"),
        ("two_dots", "several_dots"),
        ("dot_outside", "dot_outside_contact"),
        ("bad_force", "--force-n"),
        ("bad_threshold", "threshold"),
    ],
)
def test_bad_input_exits_2_with_one_line(images, tmp_path, capsys, case, expect):
    neutral = str(images["neutral"])
    target = str(images["loaded"])
    force = "0.1,0.2,-1"
    extra = []
    if case == "missing":
        target = str(tmp_path / "nope.png")
    elif case == "not_image":
        target = str(tmp_path / "text.png")
        (tmp_path / "text.png").write_text("not an image")
    elif case == "no_contact":
        target = _write(tmp_path, "dark.png", np.full((240, 320), 20, np.uint8))
    elif case == "border":
        target = _write(tmp_path, "border.png", render_contact(radius_px=40, offset_px=(130, 0), dot_px=(160, 120)))
    elif case == "no_dot":
        img = np.full((240, 320), 20, np.uint8)
        cv2.circle(img, (160, 120), 40, 200, -1)
        target = _write(tmp_path, "nodot.png", img)
    elif case == "two_dots":
        img = np.full((240, 320), 20, np.uint8)
        cv2.circle(img, (160, 120), 40, 200, -1)
        cv2.circle(img, (150, 120), 4, 30, -1)
        cv2.circle(img, (175, 120), 4, 30, -1)
        target = _write(tmp_path, "twodots.png", img)
    elif case == "dot_outside":
        img = np.full((240, 320), 20, np.uint8)
        cv2.circle(img, (160, 120), 40, 200, -1)
        cv2.circle(img, (199, 120), 5, 30, -1)
        target = _write(tmp_path, "dotout.png", img)
    elif case == "bad_force":
        force = "1,2"
    elif case == "bad_threshold":
        extra = ["--threshold", "999"]
    code = main([target, "--template", neutral, "--force-n", force, *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert expect in err


def test_linear_and_binary_options(images, capsys):
    argv = [str(images["loaded"]), "--template", str(images["neutral"]), "--force-n", f"0,{images['f_l']},-1"]
    assert main([*argv, "--eccentricity", "linear", "--method", "binary"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "binary" and math.isfinite(out["phi"])
