"""Bad input reaches the user as one line naming what is wrong, without a traceback (unless --verbose)."""

import subprocess
import sys


def _eventsae(*args):
    return subprocess.run([sys.executable, "-m", "eventsae.cli", *args], capture_output=True, text=True, timeout=180)


def test_bad_input_is_one_line_and_verbose_shows_the_traceback(tmp_path):
    out = _eventsae("sites", "--policy", "nope")
    assert out.returncode == 1
    assert out.stderr.strip().startswith("error: unknown policy 'nope'") and "Traceback" not in out.stderr
    missing = _eventsae("keyframes", "--run", str(tmp_path / "absent"))
    assert missing.returncode != 0 and "Traceback" not in missing.stderr and str(tmp_path / "absent") in missing.stderr
    verbose = _eventsae("--verbose", "sites", "--policy", "nope")
    assert verbose.returncode == 1 and "Traceback" in verbose.stderr and "PolicyError" in verbose.stderr


def test_unknown_token_set_is_refused_before_anything_is_written(tmp_path):
    run = tmp_path / "run"
    out = _eventsae("record", "--run", str(run), "--policy", "token-vla", "--site", "backbone.blocks.3.hook_resid_post",
                    "--token-kind", "bogus", "--episodes", "1", "--tasks", "reach-v3")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "--token-kind" in out.stderr
    assert "predicts_action" in out.stderr and not run.exists()


def test_ctrl_c_says_what_is_kept_and_how_to_resume(tmp_path, capsys, monkeypatch):
    """Typer turns KeyboardInterrupt into exit code 130 before the project's handlers: the line must still come."""
    import eventsae.report as report
    from eventsae.cli import run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "build_report", interrupted)
    (tmp_path / "run").mkdir()
    assert run(["report", "--run", str(tmp_path / "run")]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "run the same command again to resume" in err


def test_report_on_a_file_says_it_is_a_file(tmp_path, capsys):
    from eventsae.cli import run

    (tmp_path / "f.txt").write_text("x")
    assert run(["report", "--run", str(tmp_path / "f.txt")]) == 2
    assert "it is a file" in capsys.readouterr().err
    assert run(["report", "--run", str(tmp_path / "nowhere")]) == 2
    assert "it does not exist" in capsys.readouterr().err
