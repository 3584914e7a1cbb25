"""What a run read (nnsynth_spec.reads) and the --out folder it holds: a certificate names the digest
of exactly the bytes the run read (E020 when an input changed meanwhile, and no certificate is
written), and two runs never write into one folder at once (E021)."""

from __future__ import annotations

import hashlib
import io
import json

import pytest

from nnsynth_spec import cli, reads
from nnsynth_spec.datafile import read_columns
from nnsynth_spec.diagnostics import Source
from nnsynth_spec.files import LOCK_FILE, exclusive

from .test_certificate import SPEC
from .test_engine import PLANE


@pytest.fixture
def toy(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "plane.nnm").write_text(PLANE.format(cutoff="cutoff probability 0.01"))
    (tmp_path / "reach.ltl").write_text(SPEC.format(p=0.2))
    return ["plane.nnm", "reach.ltl", "--exhaustive", "--mc", "50", "--no-report", "--out", "o"]


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    return cli.main(argv, out=out, err=err), err.getvalue()


def test_the_readers_record_the_digest_of_what_they_read(tmp_path):
    (tmp_path / "m.nnm").write_bytes(b"model m\n")
    (tmp_path / "d.csv").write_bytes(b"\xef\xbb\xbfa,b\n1,2\n")  # with a byte order mark
    with reads.recording() as ledger:
        Source.read(tmp_path / "m.nnm")
        assert read_columns(tmp_path / "d.csv", ["a", "b"], "test").tolist() == [[1.0, 2.0]]
    assert ledger.digests == {(tmp_path / "m.nnm").resolve(): hashlib.sha256(b"model m\n").hexdigest(),
                              (tmp_path / "d.csv").resolve(): hashlib.sha256(b"\xef\xbb\xbfa,b\n1,2\n").hexdigest()}
    Source.read(tmp_path / "m.nnm")  # outside a recording: nothing kept, nothing fails
    with reads.recording() as ledger:
        Source.read(tmp_path / "m.nnm")
        (tmp_path / "m.nnm").write_bytes(b"model n\n")
        Source.read(tmp_path / "m.nnm")  # read twice, different bytes
    assert ledger.digest(tmp_path / "m.nnm", hashlib.sha256(b"model n\n").hexdigest()) is None


def test_a_run_refuses_to_certify_an_input_edited_during_it(toy, tmp_path, monkeypatch):
    real = cli._synthesise

    def edited_meanwhile(*args, **kwargs):
        (tmp_path / "reach.ltl").write_text(SPEC.format(p=0.9))  # the user edits the spec mid-run
        return real(*args, **kwargs)

    monkeypatch.setattr(cli, "_synthesise", edited_meanwhile)
    code, err = _run(toy)
    assert code == 2 and "error[E020]" in err and "reach.ltl changed while the run" in err, err
    assert not (tmp_path / "o" / "certificate.json").exists() and not (tmp_path / "o" / "controller.npz").exists()


def test_an_honest_run_names_the_digests_it_read(toy, tmp_path):
    code, err = _run(toy)
    assert code in (0, 1), err
    files = json.loads((tmp_path / "o" / "certificate.json").read_text())["files"]
    for name in ("plane.nnm", "reach.ltl"):
        assert hashlib.sha256((tmp_path / name).read_bytes()).hexdigest() in {f["sha256"] for f in files.values()}
    assert not (tmp_path / "o" / LOCK_FILE).exists()  # the lock goes with the run


def test_a_second_run_into_a_held_folder_is_refused(toy, tmp_path):
    (tmp_path / "o").mkdir()
    with exclusive(tmp_path / "o"):
        code, err = _run(toy)
        assert code == 2 and "error[E021]" in err and "in use by another nnsynth-check run" in err, err
        assert not (tmp_path / "o" / "certificate.json").exists()
    code, err = _run(toy)  # released: the folder is free again
    assert code in (0, 1), err


def test_the_lock_survives_a_holder_that_removed_it_meanwhile(tmp_path):
    """The file is removed on release; a run that opened it just before locks the path's new file."""
    with exclusive(tmp_path):
        assert (tmp_path / LOCK_FILE).read_text().isdigit()
    assert not (tmp_path / LOCK_FILE).exists()
    with exclusive(tmp_path), pytest.raises(Exception) as caught:
        with exclusive(tmp_path):
            pass
    assert getattr(caught.value, "code", None) == "E021"


def test_a_byte_order_mark_before_a_csv_header_is_no_part_of_it(tmp_path):
    """Spreadsheet programs write one; the model's check of the header refused it (E241)."""
    from nnsynth_spec import load_model

    (tmp_path / "e.csv").write_bytes(b"\xef\xbb\xbfx,u,g_x\n0.5,0,0.1\n1.5,1,0.1\n")
    (tmp_path / "m.nnm").write_text('model m\nstate x in [0, 2] step 1\ninput u in [0, 1] step 1\n'
                                    'dynamics { x\' = x + u }\nnoise gaussian std 0.5\nerror gp "e.csv"\n')
    assert load_model(tmp_path / "m.nnm").error is not None
