"""``cans sources inspect|export`` end to end (through the CLI's error boundary)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import pytest

from cans.agents.cli import main
from cans.agents.cli.sources import INSPECT_KEYS


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _inspect_json(capsys, *argv: str) -> dict:
    code, out, err = _run(capsys, "sources", "inspect", *argv, "--json")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0])


def test_inspect_fr1_rpy_reports_100_frames(capsys, shared_data: Path) -> None:
    got = _inspect_json(capsys, f"tum:{shared_data / 'tum_fr1_rpy'}")
    assert tuple(got) == INSPECT_KEYS
    assert got["frames"] == 100 and got["fx"] == 517.3
    assert (got["width"], got["height"]) == (640, 480)
    assert got["t_start"] == 1305031229.528748 and got["t_end"] == 1305031232.825767
    assert got["has_ground_truth"] is True
    assert 70 < got["valid_depth_pct"] < 76


def test_inspect_is_deterministic(capsys, shared_data: Path) -> None:
    argv = ("sources", "inspect", f"tum:{shared_data / 'tum_fr1_desk'}", "--frames", "3", "--json")
    a = _run(capsys, *argv)
    b = _run(capsys, *argv)
    assert a == b and a[0] == 0
    assert json.loads(a[1])["frames"] == 3


@pytest.mark.timeout(120)
def test_inspect_oni(capsys, shared_data: Path) -> None:
    got = _inspect_json(capsys, f"oni:{shared_data / 'openni_oni_kinect' / 'test.oni'}")
    assert 10 <= got["frames"] <= 12
    assert (got["fx"], got["cx"], got["has_ground_truth"]) == (525.0, 319.5, False)


def test_inspect_synthetic_is_identical_on_every_run(capsys) -> None:
    argv = ("sources", "inspect", "synthetic:5", "--frames", "2", "--json")
    a, b = _run(capsys, *argv), _run(capsys, *argv)
    assert a == b and a[0] == 0
    assert json.loads(a[1])["has_ground_truth"] is True


def test_table_and_contact_sheet(capsys, shared_data: Path, tmp_path: Path) -> None:
    sheet = tmp_path / "sheet.png"
    code, out, err = _run(
        capsys,
        "sources",
        "inspect",
        f"tum:{shared_data / 'tum_fr1_desk'}",
        "--frames",
        "6",
        "--contact-sheet",
        str(sheet),
    )
    assert code == 0, err
    assert "frames            6" in out and "517.30" in out
    img = cv2.imread(str(sheet))
    assert img.shape == (4 * 240, 2 * 320, 3)  # four rows of colour | depth
    # the right half is a depth colour map, the left the photo: they differ
    assert (img[:, :320] != img[:, 320:]).mean() > 0.5


def test_export_then_inspect(capsys, shared_data: Path, tmp_path: Path) -> None:
    out_dir = tmp_path / "export"
    code, out, err = _run(
        capsys,
        "sources",
        "export",
        f"tum:{shared_data / 'tum_fr1_desk'}",
        "--frames",
        "3",
        "--out",
        str(out_dir),
    )
    assert code == 0, err
    assert "wrote 3 frames" in out
    a = _inspect_json(capsys, f"tum:{shared_data / 'tum_fr1_desk'}", "--frames", "3")
    b = _inspect_json(capsys, f"tum:{out_dir}")
    assert b["frames"] == 3 and b["fx"] == 517.3 and b["has_ground_truth"] is True
    assert (b["t_start"], b["t_end"]) == (a["t_start"], a["t_end"])
    assert abs(b["valid_depth_pct"] - a["valid_depth_pct"]) < 1e-9


def test_skip_bad_flag(capsys, shared_data: Path, tmp_path: Path) -> None:
    folder = tmp_path / "tum_fr1_desk"
    shutil.copytree(shared_data / "tum_fr1_desk", folder)
    lines = (folder / "rgb.txt").read_text().splitlines()
    lines[5] = lines[5].split()[0] + " rgb/missing.png"
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n")
    code, out, err = _run(capsys, "sources", "inspect", f"tum:{folder}", "--json")
    assert code == 2 and "missing.png" in err and out == ""
    assert len(err.strip().splitlines()) == 1
    got = _inspect_json(capsys, f"tum:{folder}", "--skip-bad")
    assert got["frames"] == 8


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (("sources", "inspect", "tum:/no/such/folder"), "not found"),
        (("sources", "inspect", "kinect:x"), "unknown source kind"),
        (("sources", "inspect", "synthetic", "--frames", "0"), "--frames"),
        (("sources", "inspect", "synthetic", "--set", "imaging.sources.nope=1"), "nope"),
    ],
)
def test_errors_exit_2_with_one_line(capsys, argv, match) -> None:
    code, out, err = _run(capsys, *argv)
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1
