"""deploy/params/: the parameter files a ground station loads (QGC ``.params`` for PX4, ``.param`` for ArduPilot)
parse as those tools read them and say what the tables of deploy/PX4.md and deploy/ArduPilot.md say, so that
editing one without the other fails here; the PX4 types agree with the mock autopilot's (sitl)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sitl.ekf_fusion import PX4_PROFILES
from sitl.mock_autopilot import DEFAULT_PARAMS

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
PARAMS = DEPLOY / "params"
INT32, REAL32 = 6, 9  # MAV_PARAM_TYPE
PROFILES = {"A": "px4-profile-A-monitor.params", "B": "px4-profile-B-gnss-anchored.params",
            "C": "px4-profile-C-turbine-anchored.params"}
#: in ArduPilot.md's table but deliberately not in the file (the file's header says why)
AP_BY_HAND = {"BRD_SER2_RTSCTS"}


def read_qgc(path: Path) -> dict[str, tuple[float, int]]:
    """What QGC's ParameterManager reads: '#' lines skipped, 5 tab-separated fields, one component (1/1)."""
    out: dict[str, tuple[float, int]] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = line.split("\t")
        assert len(fields) == 5, f"{path.name}:{n}: {len(fields)} tab-separated fields, QGC needs 5"
        vehicle, component, name, value, ptype = fields
        assert (vehicle, component) == ("1", "1"), f"{path.name}:{n}"
        assert re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name), f"{path.name}:{n}: {name!r} (16 chars at most)"
        assert int(ptype) in (INT32, REAL32), f"{path.name}:{n}"
        if int(ptype) == INT32:
            assert re.fullmatch(r"-?\d+", value), f"{path.name}:{n}: INT32 {name} = {value!r}"
        assert name not in out, f"{path.name}:{n}: {name} twice"
        out[name] = (float(value), int(ptype))
    return out


def read_ardupilot(path: Path) -> dict[str, float]:
    """``NAME,VALUE`` (Mission Planner; MAVProxy reads the comma as a space), '#' comments."""
    out: dict[str, float] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        name, value = line.replace(",", " ").split()
        assert re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name), f"{path.name}:{n}: {name!r}"
        assert name not in out, f"{path.name}:{n}: {name} twice"
        out[name] = float(value)
    return out


def table_rows(doc: str, heading: str) -> list[list[str]]:
    """The cells of the first table under the heading that starts with ``heading`` (header rows dropped)."""
    section = re.split(r"^## " + re.escape(heading) + r".*$", doc, maxsplit=1, flags=re.M)[1]
    section = re.split(r"^## ", section, maxsplit=1, flags=re.M)[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|")]
    return [r for r in rows[2:]]  # header and |---|


def doc_values(rows: list[list[str]]) -> dict[str, float | None]:
    """Parameter -> the table's value (the first number of its cell; None: 'see profiles'). A row naming several
    (`EK3_SRC1_POSXY` / `_VELXY` ..., or `EKF2_EV_POS_X`, `..._Y`) takes one value each (``3 / 3 / 1``) or one
    for all."""
    out: dict[str, float | None] = {}
    for cells in rows:
        names = re.findall(r"`(_?[A-Z0-9_]+)`", cells[0])
        if not names or names[0].startswith("_"):
            continue
        prefix = names[0].rsplit("_", 1)[0]
        names = [prefix + n if n.startswith("_") else n for n in names]
        cell = cells[1].replace("*", "")
        if "see profiles" in cell:
            out.update(dict.fromkeys(names, None))
            continue
        parts = cell.split("/") if len(names) > 1 and "/" in cell else [cell] * len(names)
        assert len(parts) == len(names), cells
        for name, part in zip(names, parts, strict=True):
            m = re.search(r"-?\d+(?:\.\d+)?", part)
            assert m, f"no value for {name} in {cells[1]!r}"
            out[name] = float(m.group())
    return out


def px4_profile_table(doc: str) -> dict[str, dict[str, float]]:
    section = doc.split("So there are three useful set-ups:", 1)[1]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    header = re.findall(r"`([A-Z0-9_]+)`", lines[0])
    out: dict[str, dict[str, float]] = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        letter = re.match(r"\*\*([A-C])\.", cells[0])
        assert letter, line
        out[letter.group(1)] = {
            name: float(re.match(r"\d+", c).group())  # type: ignore[union-attr]
            for name, c in zip(header, cells[1:4], strict=True)
        }
    return out


@pytest.fixture(scope="module")
def px4_doc() -> str:
    return (DEPLOY / "PX4.md").read_text()


def test_px4_link_file_is_the_link_table(px4_doc: str) -> None:
    want = doc_values(table_rows(px4_doc, "1. The companion link"))
    got = read_qgc(PARAMS / "px4-link-telem2.params")
    assert {k: v for k, (v, _) in got.items()} == want


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_px4_profile_files_are_the_ekf2_and_profile_tables(px4_doc: str, profile: str) -> None:
    got = read_qgc(PARAMS / PROFILES[profile])
    ekf2 = doc_values(table_rows(px4_doc, "2. EKF2 parameters"))
    prof = px4_profile_table(px4_doc)[profile]
    assert set(prof) <= set(ekf2)
    want = {**{k: v for k, v in ekf2.items() if v is not None}, **prof}
    # PX4.md, "What the app asks for": MAV_ODOM_LP back to 0 before fused flights; 1 (the link table's) in A
    want["MAV_ODOM_LP"] = 1.0 if profile == "A" else 0.0
    assert "back to 0 before fused flights" in px4_doc.replace("\n", " ")
    assert {k: v for k, (v, _) in got.items()} == want
    # what the SITL's emulated EKF2 flies as this profile
    assert {k: got[k][0] for k in PX4_PROFILES[profile]} == {k: v for k, (v, _) in PX4_PROFILES[profile].items()}


def test_px4_parameter_types_are_px4s() -> None:
    """INT32 or REAL32 as PX4 declares them (the mock autopilot's table); a float where PX4 has an int is what
    PX4.md warns of ("reads back as 11.0")."""
    for f in ["px4-link-telem2.params", *PROFILES.values()]:
        for name, (_, ptype) in read_qgc(PARAMS / f).items():
            if name in DEFAULT_PARAMS:
                assert ptype == (INT32 if DEFAULT_PARAMS[name][1] else REAL32), f"{f}: {name}"
            elif name.startswith(("MAV_", "SER_")):
                assert ptype == INT32, f"{f}: {name}"


def test_ardupilot_file_is_the_parameter_table() -> None:
    doc = (DEPLOY / "ArduPilot.md").read_text()
    want = {k: v for k, v in doc_values(table_rows(doc, "Parameters")).items() if k not in AP_BY_HAND}
    assert read_ardupilot(PARAMS / "ardupilot-copter.param") == want

