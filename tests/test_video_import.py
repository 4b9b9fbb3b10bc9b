"""`vgaifoso demos import`: a user's MP4 and GIF files as video-only demos, from real rendered episodes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vgaifoso_core.config import EnvConfig
from vgaifoso_core.demos import NO_SEED, load_demo_video, states_path_for

REPO = Path(__file__).resolve().parent.parent
IP = "InvertedPendulum-v5"


def vgaifoso(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vgaifoso_cli.commands", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


@pytest.fixture(scope="module")
def filmed(tmp_path_factory) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """One expert episode at 128x128 as an MP4 (300 frames) and a GIF (60 frames), and the same episode
    as the run's own 64x64 frames, to compare the imports with."""
    import imageio.v2 as imageio

    from vgaifoso_demonstrators.experts import load_expert, record_demos

    act = load_expert(IP).act
    big, _ = record_demos(act, EnvConfig(frame_height=128, frame_width=128), 1, 31)
    small, _ = record_demos(act, EnvConfig(), 1, 31)
    folder = tmp_path_factory.mktemp("videos")
    mp4, gif = folder / "expert.mp4", folder / "expert.gif"
    writer = imageio.get_writer(mp4, format="FFMPEG", fps=30, macro_block_size=1, quality=9)
    for frame in big.frames[:300]:
        writer.append_data(frame)
    writer.close()
    imageio.mimsave(gif, list(big.frames[:60]), duration=1 / 30, loop=0)
    return mp4, gif, small.frames[:300], big.frames


def test_mp4_split_at_marks_resized_to_the_run_frames(filmed, tmp_path):
    mp4, _, run_frames, _ = filmed
    out = tmp_path / "imp.npz"
    proc = vgaifoso("demos", "import", str(mp4), "--env", IP, "--out", str(out), "--demo-return", "1000",
                    "--episode-starts", "0,120")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["episode_lengths"] == [120, 180] and result["frames"] == 300
    assert "viewpoint must match" in proc.stderr and "InvertedPendulum-v5" in proc.stderr
    video = load_demo_video(out, expect=EnvConfig())
    assert video.frames.shape == (300, 64, 64, 3) and video.seeds == (NO_SEED, NO_SEED)
    assert video.returns == (1000.0, 1000.0) and not states_path_for(out).exists()  # no states in a video
    # an MP4 of 128x128 frames, shrunk to 64x64, is close to what the run renders at 64x64 itself
    error = np.abs(video.frames.astype(np.int16) - run_frames.astype(np.int16)).mean()
    assert error < 4.0, error
    import imageio.v2 as imageio

    sheet = np.asarray(imageio.imread(Path(result["viewpoint"])))
    assert sheet.shape == (64 * 4, (2 * 64 + 2) * 4, 3)
    left, right = sheet[:, : 64 * 4], sheet[:, (64 + 2) * 4:]
    assert np.abs(left.astype(np.int16) - right.astype(np.int16)).mean() < 4.0  # same camera: alike


def test_one_episode_per_file_and_per_episode_returns(filmed, tmp_path):
    mp4, gif, _, big = filmed
    out = tmp_path / "two.npz"
    proc = vgaifoso("demos", "import", str(mp4), str(gif), "--env", IP, "--out", str(out),
                    "--demo-return", "1000,990.5", "--frame-size", "48")
    assert proc.returncode == 0, proc.stderr[-2000:]
    video = load_demo_video(out)
    assert video.episode_lengths == (300, 60) and video.returns == (1000.0, 990.5)
    assert video.frame_height == video.frame_width == 48
    # a GIF of these few colours decodes exactly, so its frames are the 128x128 frames shrunk
    from vgaifoso_demonstrators.video_import import resize_frames

    assert np.array_equal(video.frames[300:], resize_frames(big[:60], 48, 48))


@pytest.mark.parametrize("args, phrase", [
    (["{tmp}/clip.txt"], "VIDEO"),
    (["{tmp}/none.mp4"], "does not exist"),
    (["{mp4}", "--out-suffix"], "must end in .npz"),
    (["{mp4}", "--episode-starts", "0,299"], "at least 2"),
    (["{mp4}", "--episode-starts", "0,400"], "--episode-starts"),
    (["{mp4}", "--demo-return", "1,2,3"], "--demo-return"),
])
def test_bad_input_is_one_line(args, phrase, filmed, tmp_path):
    (tmp_path / "clip.txt").write_text("not a video")
    out = tmp_path / ("a.mp4" if "--out-suffix" in args else "a.npz")
    args = [a.format(tmp=tmp_path, mp4=filmed[0]) for a in args if a != "--out-suffix"]
    if "--demo-return" not in args:
        args += ["--demo-return", "1000"]
    proc = vgaifoso("demos", "import", *args, "--env", IP, "--out", str(out))
    errors = [line for line in proc.stderr.splitlines() if line.startswith("vgaifoso: error:")]
    assert proc.returncode == 2 and len(errors) == 1 and phrase in errors[0], proc.stderr[-2000:]
    assert not out.exists() and not out.with_name("a.viewpoint.png").exists()
