"""The session's metadata in the NWB file: what the DANDI archive's validator asks for."""

import json

import numpy as np
import pytest

from lfmloc.errors import InputError

pytest.importorskip("pynwb")

from lfmloc.traces.nwb import (  # noqa: E402
    PLACEHOLDER_DESCRIPTION,
    SessionMetadata,
    read_session_metadata,
    session_metadata,
    write_nwb,
)

META = {
    "session_description": "spontaneous activity, 60 s",
    "experimenter": ["Doe, Jane"],
    "institution": "Example Institute",
    "lab": "Light-field lab",
    "keywords": ["light-field microscopy", "calcium imaging"],
    "experiment_description": "larval zebrafish, whole-brain GCaMP6s imaging",
    "subject": {"subject_id": "fish-1", "species": "Danio rerio", "sex": "U", "age": "P6D"},
}


def _write(path, session):
    cells = {
        "x_um": np.array([0.0, 10.0]),
        "y_um": np.array([0.0, -5.0]),
        "z_um": np.array([0.0, 12.0]),
    }
    t = np.random.default_rng(0).random((20, 2)) * 100
    return write_nwb(path, cells, t, t / 50 - 1, 10.0, {"stack": "raw.tif"}, session=session)


def _messages(path):
    inspector = pytest.importorskip("nwbinspector")
    return list(inspector.inspect_nwbfile(nwbfile_path=str(path)))


def test_a_file_with_metadata_has_nothing_critical_and_reads_back(tmp_path):
    import pynwb
    from nwbinspector import Importance

    meta_file = tmp_path / "session.json"
    meta_file.write_text(json.dumps(META))
    path = _write(tmp_path / "s.nwb", read_session_metadata(meta_file))
    msgs = _messages(path)
    assert not [m for m in msgs if m.importance == Importance.CRITICAL], msgs
    with pynwb.NWBHDF5IO(str(path), "r") as io:
        nwb = io.read()
        assert nwb.subject.subject_id == "fish-1" and nwb.subject.species == "Danio rerio"
        assert list(nwb.experimenter) == ["Doe, Jane"]
        assert nwb.session_description == META["session_description"]
        assert "raw.tif" in nwb.notes  # the run's own record is kept beside


def test_without_metadata_the_file_warns_and_labels_its_placeholder(tmp_path):
    import pynwb

    with pytest.warns(UserWarning, match="no subject.*DANDI"):
        path = _write(tmp_path / "s.nwb", None)
    with pynwb.NWBHDF5IO(str(path), "r") as io:
        assert io.read().session_description == PLACEHOLDER_DESCRIPTION
    from nwbinspector import Importance

    critical = [m for m in _messages(path) if m.importance == Importance.CRITICAL]
    assert any("subject" in m.message.lower() for m in critical)  # what the warning means


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"experimentor": "Doe"}, r"unknown key\(s\) experimentor"),
        ({"institution": 3}, r"institution must be text \(got int 3\)"),
        ({"keywords": [1, 2]}, r"keywords must be text or a list of text"),
        ({"subject": {"species": "Danio rerio"}}, r"needs a subject_id"),
        ({"subject": {"subject_id": "a", "colour": "red"}}, r"subject: unknown key\(s\) colour"),
        ("session.json", r"must be a dict or a SessionMetadata \(got str\)"),
    ],
)
def test_bad_metadata_is_refused_in_one_line(bad, match):
    with pytest.raises(InputError, match=match) as exc:
        session_metadata(bad)
    assert "\n" not in str(exc.value)


def test_yaml_and_nwb_conversion_layout(tmp_path):
    yaml = pytest.importorskip("yaml")
    p = tmp_path / "s.yaml"
    p.write_text(
        yaml.safe_dump(
            {
                "NWBFile": {"lab": "L", "experimenter": "Doe, Jane"},
                "Subject": {"subject_id": "m1", "species": "Mus musculus"},
            }
        )
    )
    meta = read_session_metadata(p)
    assert isinstance(meta, SessionMetadata)
    assert meta.lab == "L" and meta.experimenter == ("Doe, Jane",)
    assert meta.subject is not None and meta.subject.species == "Mus musculus"
