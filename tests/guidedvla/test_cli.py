"""The `guidedvla` command line: subcommands registered by entry point; bad input is one sentence."""

from guidedvla.checkpoint import save_checkpoint
from guidedvla.cli import main
from tests.helpers import guided


def test_inspect_prints_a_head_table_for_a_checkpoint(tmp_path, capsys):
    save_checkpoint(tmp_path / "m.safetensors", guided("all"))
    assert main(["inspect", "--ckpt", str(tmp_path / "m.safetensors")]) == 0
    out = capsys.readouterr().out
    assert "guided layers [4, 5]" in out and "object" in out and "depth" in out


def test_bad_checkpoint_is_one_sentence_not_a_traceback(tmp_path, capsys):
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    assert main(["inspect", "--ckpt", str(tmp_path / "bad.safetensors")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: checkpoint ") and "Traceback" not in err and len(err.splitlines()) == 1


def test_unknown_preset_is_one_sentence(capsys):
    assert main(["inspect", "--preset", "huge"]) == 2
    assert "unknown model preset 'huge'" in capsys.readouterr().err


def test_inspect_reads_a_real_dataset_frame(tmp_path, capsys, fixtures_dir):
    save_checkpoint(tmp_path / "m.safetensors", guided("all"))
    data = str(fixtures_dir / "lerobot_v3" / "sample_a")
    assert main(["inspect", "--ckpt", str(tmp_path / "m.safetensors"), "--data", data, "--frame", "3"]) == 0
    assert "episode 0 frame 3" in capsys.readouterr().out
    assert main(["inspect", "--ckpt", str(tmp_path / "m.safetensors"), "--data", data, "--episode", "9"]) == 2
    assert "--episode 9 --frame 0 is not in" in capsys.readouterr().err


def test_readme_inspect_reads_a_demo_frame_through_the_checkpoints_processor(capsys):
    """README tour: `guidedvla inspect --ckpt demo:guidedvla --data demo:data --frame 20`."""
    assert main(["inspect", "--ckpt", "demo:guidedvla", "--data", "demo:data", "--frame", "20"]) == 0
    out = capsys.readouterr().out
    assert "episode 0 frame 20" in out and "skill head distribution" in out
