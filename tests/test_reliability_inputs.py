"""Input validation at the boundaries: CLI flags (appfusion_addon/cli.py) and
core.session.Settings reject bad values with a message naming the parameter and its range."""
from __future__ import annotations

import pytest

from appfusion.appfusion_addon.cli import main
from appfusion.core.session import Settings


@pytest.mark.parametrize("argv, words", [
    (["demo", "--points", "10"], ["--points", "1000", "2000000", "10"]),
    (["demo", "--points", "3000000"], ["--points", "between"]),
    (["demo", "--points", "many"], ["--points", "integer", "many"]),
    (["demo", "--clusters", "0"], ["--clusters", "1", "16"]),
    (["demo", "--clusters", "17"], ["--clusters", "1", "16"]),
    (["demo", "--seed", "-1"], ["--seed", "0"]),
    (["demo", "--frames", "5"], ["--frames", "20", "20000"]),
    (["demo", "--integrator", "magic"], ["--integrator", "fast", "haar", "exact"]),
    (["demo", "--texture-size", "300"], ["--texture-size", "256", "4096"]),
    (["simulate", "--out", "x", "--frames", "3"], ["--frames", "10", "100000"]),
    (["scan", "--input", "x"], ["--output"]),
])
def test_cli_flags_name_parameter_and_range(capsys, argv, words):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)


def test_cli_unknown_stage_and_missing_input_exit_2(capsys, tmp_path):
    assert main(["scan", "--input", str(tmp_path / "nope.afrec"), "--output", str(tmp_path / "o")]) == 2
    assert "nope.afrec" in capsys.readouterr().err
    assert main(["simulate", "--preset", "no-such", "--out", str(tmp_path / "s")]) == 2
    assert "--preset" in capsys.readouterr().err


def test_cli_scan_stages_flag_names_unknown_stage(capsys, tmp_path):
    from appfusion.core.recording.writer import RecordingWriter, default_meta

    RecordingWriter(tmp_path / "r.afrec", default_meta()).close()
    code = main(["scan", "--input", str(tmp_path / "r.afrec"), "--output", str(tmp_path / "o"),
                 "--stages", "geometry,teleport"])
    assert code == 2 and "teleport" in capsys.readouterr().err


@pytest.mark.parametrize("kw, words", [
    ({"n_points": 999}, ["n_points", "1000", "2000000"]),
    ({"n_points": 2_000_001}, ["n_points", "1000", "2000000"]),
    ({"n_clusters": 0}, ["n_clusters", "1", "16"]),
    ({"n_clusters": 17}, ["n_clusters", "1", "16"]),
    ({"integrator": "euler"}, ["integrator", "exact", "haar", "fast"]),
    ({"texture_size": 1000}, ["texture_size", "256", "4096"]),
])
def test_settings_reject_with_parameter_and_range(kw, words):
    with pytest.raises(ValueError) as e:
        Settings(**kw).validate()
    for w in words:
        assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize("kw", [{"n_points": "lots"}, {"n_clusters": None}, {"texture_size": 2048.5},
                                {"seed": -1}, {"n_points": float("nan")}])
def test_settings_wrong_types_are_value_errors_naming_the_parameter(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        Settings(**kw).validate()
