"""The demo file format: round trips, stack/transition indexing, and every refusal of a bad file."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from vgaifoso_core.config import CameraConfig, EnvConfig
from vgaifoso_core.demos import (
    DEMO_SCHEMA_VERSION,
    DemoError,
    DemoVideo,
    ExpertStates,
    StatesPurpose,
    camera_to_dict,
    load_demo_video,
    load_expert_states,
    save_demos,
    states_path_for,
)
from vgaifoso_core.frames import stacks_to_channels

H, W, K = 16, 20, 3
LENGTHS = (4, 2, 5)  # frames per episode
ENV = "InvertedPendulum-v5"


def make_frames(lengths: tuple[int, ...] = LENGTHS, seed: int = 0) -> np.ndarray:
    """Random frames, each tagged in pixel [0, 0, 0] with its global index so gathers are checkable."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(sum(lengths), H, W, 3), dtype=np.uint8)
    frames[:, 0, 0, 0] = np.arange(sum(lengths))
    return frames


def make_video(lengths: tuple[int, ...] = LENGTHS, seed: int = 0, env_id: str = ENV) -> DemoVideo:
    return DemoVideo(
        env_id=env_id, frame_height=H, frame_width=W, frame_stack=K,
        camera=camera_to_dict(CameraConfig(mode="free", distance=2.0, lookat=(0.0, 0.0, 0.5))),
        seeds=tuple(range(100, 100 + len(lengths))),
        returns=tuple(float(10 * n) + 0.25 for n in lengths),
        episode_lengths=lengths, frames=make_frames(lengths, seed),
    )


def make_states(video: DemoVideo, dim: int = 4, seed: int = 0) -> ExpertStates:
    rng = np.random.default_rng(seed)
    return ExpertStates(env_id=video.env_id, episode_lengths=video.episode_lengths,
                        states=rng.normal(size=(video.num_frames, dim)))


def tags(stacks: np.ndarray) -> np.ndarray:
    """Global frame index of every frame in a [B, k, H, W, 3] stack."""
    return stacks[:, :, 0, 0, 0].astype(np.int64)


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, DemoVideo, ExpertStates]:
    video = make_video()
    states = make_states(video)
    path = save_demos(tmp_path / "demos" / "pend.npz", video, states)
    return path, video, states


def env_config(**kw: Any) -> EnvConfig:
    base: dict[str, Any] = {"id": ENV, "frame_height": H, "frame_width": W, "frame_stack": K}
    base.update(kw)
    return EnvConfig(**base)


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]


def read_raw(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def meta_of(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    return json.loads(arrays["meta"].tobytes().decode())


def meta_bytes(meta: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)


# ----------------------------------------------------------------------------------------------
# Round trip and layout


def test_round_trip(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    path, video, states = saved
    loaded = load_demo_video(path, expect=env_config())
    assert loaded == video
    assert loaded.source == path
    assert loaded.camera == {"mode": "free", "track_body": None, "distance": 2.0, "azimuth": None,
                             "elevation": None, "lookat": [0.0, 0.0, 0.5]}
    assert loaded.returns == video.returns and loaded.seeds == (100, 101, 102)
    assert loaded.frames.dtype == np.uint8 and loaded.frames.shape == (11, H, W, 3)
    assert loaded.mean_return == pytest.approx(np.mean(video.returns))
    s = load_expert_states(path, loaded, StatesPurpose.GAIFO_PRIVILEGED)
    assert s == states and s.states.dtype == np.float64
    # The states path works as well as the video path.
    assert load_expert_states(states_path_for(path), loaded, StatesPurpose.OBSERVER_ANALYSIS) == states


def test_states_path_is_beside_video(tmp_path: Path) -> None:
    assert states_path_for(tmp_path / "x.npz") == tmp_path / "x.expert-states.npz"
    assert states_path_for("a/b.c.npz") == Path("a/b.c.expert-states.npz")


def test_video_file_holds_only_frames_and_metadata(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    path, video, _ = saved
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == ["frames.npy", "meta.npy"]
    raw = read_raw(path)
    assert raw["meta"].dtype == np.uint8 and raw["frames"].dtype == np.uint8
    meta = meta_of(raw)
    assert set(meta) == {"kind", "schema_version", "env_id", "frame_height", "frame_width",
                         "frame_stack", "camera", "seeds", "returns", "episode_lengths",
                         "frames_sha256"}
    assert meta["schema_version"] == DEMO_SCHEMA_VERSION
    with zipfile.ZipFile(states_path_for(path)) as zf:
        assert sorted(zf.namelist()) == ["meta.npy", "states.npy"]


def test_episode_indexing() -> None:
    v = make_video()
    assert v.num_episodes == 3
    assert v.episode_starts.tolist() == [0, 4, 6]
    assert v.episode_starts.dtype == np.int64
    assert v.frame_episode_start.tolist() == [0] * 4 + [4] * 2 + [6] * 5
    assert v.time_index().tolist() == [0, 1, 2, 3, 0, 1, 0, 1, 2, 3, 4]


def test_stacks_padded_at_episode_start_and_never_cross() -> None:
    v = make_video()
    s = v.stacks(np.array([0, 1, 2, 3, 4, 5, 6, 7, 10]))
    assert s.shape == (9, K, H, W, 3) and s.dtype == np.uint8
    assert tags(s).tolist() == [
        [0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3],  # episode 0
        [4, 4, 4], [4, 4, 5],                        # episode 1: never reaches back into episode 0
        [6, 6, 6], [6, 6, 7], [8, 9, 10],            # episode 2
    ]
    np.testing.assert_array_equal(s[4], np.repeat(v.frames[4][None], K, axis=0))
    # Every stack of every frame stays within its frame's episode.
    allx = tags(v.stacks(np.arange(v.num_frames)))
    assert (allx >= v.frame_episode_start[:, None]).all()
    assert (allx <= np.arange(v.num_frames)[:, None]).all()
    with pytest.raises(IndexError):
        v.stacks([v.num_frames])
    # The CNN's layout of the same stacks, and of longer spans (VGAIfO's k+1 frames)
    np.testing.assert_array_equal(v.channel_stacks(np.arange(v.num_frames)), stacks_to_channels(v.stacks(np.arange(v.num_frames))))
    span = v.channel_stacks(np.array([3, 5]), K + 1)
    assert span.shape == (2, H, W, 3 * (K + 1)) and span[:, 0, 0, ::3].tolist() == [[0, 1, 2, 3], [4, 4, 4, 5]]
    with pytest.raises(IndexError):
        v.channel_stacks([v.num_frames])


def test_transitions_never_cross_episodes() -> None:
    v = make_video()
    t, t1 = v.transitions()
    assert len(t) == v.num_frames - v.num_episodes == 8
    assert t.tolist() == [0, 1, 2, 4, 6, 7, 8, 9]
    assert (t1 == t + 1).all()
    assert (v.frame_episode_start[t] == v.frame_episode_start[t1]).all()


def test_first(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    path, video, states = saved
    loaded = load_demo_video(path)
    two = loaded.first(2)
    assert two.episode_lengths == (4, 2) and two.seeds == (100, 101) and two.num_frames == 6
    np.testing.assert_array_equal(two.frames, video.frames[:6])
    assert loaded.first(3) == loaded
    s2 = states.first(2)
    assert s2.episode_lengths == (4, 2)
    np.testing.assert_array_equal(s2.states, states.states[:6])
    # States loaded for a video cut with first(n) are the same first n episodes.
    assert load_expert_states(path, two, StatesPurpose.OBSERVER_ANALYSIS) == s2
    with pytest.raises(DemoError, match=r"holds 3 demonstration trajectories but 5 were asked for"):
        loaded.first(5)
    with pytest.raises(DemoError, match=str(path)):
        loaded.first(5)
    with pytest.raises(DemoError, match="at least 1"):
        loaded.first(0)
    with pytest.raises(DemoError, match="holds 3"):
        states.first(4)


def test_constructor_refuses_inconsistent_fields() -> None:
    v = make_video()
    with pytest.raises(DemoError, match="episode lengths sum to 12"):
        DemoVideo(v.env_id, H, W, K, v.camera, v.seeds, v.returns, (4, 2, 6), v.frames)
    with pytest.raises(DemoError, match="at least 2"):
        DemoVideo(v.env_id, H, W, K, v.camera, (1, 2, 3, 4), (1.0,) * 4, (4, 2, 4, 1), v.frames)
    with pytest.raises(DemoError, match="one of each per episode"):
        DemoVideo(v.env_id, H, W, K, v.camera, (1, 2), v.returns, v.episode_lengths, v.frames)
    with pytest.raises(DemoError, match="not uint8"):
        DemoVideo(v.env_id, H, W, K, v.camera, v.seeds, v.returns, v.episode_lengths,
                  v.frames.astype(np.float32))


# ----------------------------------------------------------------------------------------------
# Writing: atomic, never overwriting by accident


def test_no_overwrite_leaves_existing_file_untouched(tmp_path: Path) -> None:
    path = save_demos(tmp_path / "d.npz", make_video(seed=1), make_states(make_video(seed=1)))
    before = path.read_bytes(), states_path_for(path).read_bytes()
    for states in (None, make_states(make_video(seed=2))):
        with pytest.raises(DemoError, match=r"already exists.*overwrite=True"):
            save_demos(path, make_video(seed=2), states)
        assert (path.read_bytes(), states_path_for(path).read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.expert-states.npz", "d.npz"]


def test_states_file_alone_blocks_the_save(tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    states_path_for(path).write_bytes(b"precious")
    with pytest.raises(DemoError, match="expert-states.npz already exists"):
        save_demos(path, make_video(), make_states(make_video()))
    assert not path.exists() and states_path_for(path).read_bytes() == b"precious"


def test_overwrite_replaces_and_leaves_no_temp(tmp_path: Path) -> None:
    path = save_demos(tmp_path / "d.npz", make_video(seed=1))
    new = make_video(seed=2)
    save_demos(path, new, make_states(new), overwrite=True)
    assert load_demo_video(path) == new
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.expert-states.npz", "d.npz"]


def test_failed_write_leaves_no_temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        save_demos(tmp_path / "d.npz", make_video())
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_bad_paths_and_mismatched_states(tmp_path: Path) -> None:
    v = make_video()
    with pytest.raises(DemoError, match="must end in .npz"):
        save_demos(tmp_path / "d.bin", v)
    with pytest.raises(DemoError, match="must end in .npz"):
        save_demos(tmp_path / "d.expert-states.npz", v)
    other = make_video(lengths=(3, 3, 5))
    with pytest.raises(DemoError, match="episode lengths differ"):
        save_demos(tmp_path / "d.npz", v, make_states(other))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# Loading: every refusal names the file and the problem


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _flip_stored_byte(path: Path) -> None:
    """Flip a byte of the compressed frames inside the zip: zip's CRC or zlib catches it."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("frames.npy")
    data[info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _tamper_frames(path: Path) -> None:
    """A well-formed archive whose frames differ by one pixel from those the checksum was made of."""
    raw = read_raw(path)
    raw["frames"] = raw["frames"].copy()
    raw["frames"][3, 5, 7, 1] ^= 0x01
    write_npz(path, **raw)


def _with_meta(**changes: Any) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        raw = read_raw(path)
        meta = meta_of(raw)
        meta.update(changes)
        raw["meta"] = meta_bytes(meta)
        write_npz(path, **raw)
    return edit


def _add_array(name: str) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        raw = read_raw(path)
        raw[name] = np.zeros((11, 4))
        write_npz(path, **raw)
    return edit


def _drop_array(name: str) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        raw = read_raw(path)
        del raw[name]
        write_npz(path, **raw)
    return edit


def _object_array(path: Path) -> None:
    raw = read_raw(path)
    with open(path, "wb") as fh:
        np.savez(fh, meta=raw["meta"], frames=np.array([{"a": 1}], dtype=object))


def _frames_resized(path: Path) -> None:
    raw = read_raw(path)
    frames = raw["frames"][:, :8]
    meta = meta_of(raw)
    meta["frames_sha256"] = hashlib.sha256(frames.tobytes()).hexdigest()
    write_npz(path, meta=meta_bytes(meta), frames=frames)


VIDEO_ERRORS: list[tuple[str, Callable[[Path], None], str]] = [
    ("truncated", _truncate, "is corrupt or truncated"),
    ("garbage", _garbage, "is corrupt or truncated"),
    ("empty", _empty, "is corrupt or truncated"),
    ("flipped stored byte", _flip_stored_byte, "is corrupt or truncated"),
    ("checksum", _tamper_frames, "fails its checksum"),
    ("schema version", _with_meta(schema_version=0), "schema version 0 but this vgaifoso reads version 1"),
    ("newer schema", _with_meta(schema_version=2), "upgrade vgaifoso"),
    ("states inside", _add_array("states"), "holds 'states' but demo videos are video-only"),
    ("actions inside", _add_array("actions"), "holds 'actions' but demo videos are video-only"),
    ("unknown array", _add_array("extras"), "unexpected arrays ['extras']"),
    ("no frames", _drop_array("frames"), "missing the arrays ['frames']"),
    ("object array", _object_array, "object array 'frames'"),
    ("lengths", _with_meta(episode_lengths=[4, 2, 6]), "episode lengths sum to 12 but there are 11 frames"),
    ("short episode", _with_meta(episode_lengths=[4, 2, 4, 1], seeds=[1, 2, 3, 4],
                                 returns=[0.0] * 4), "an episode of 1 frames"),
    ("per-episode fields", _with_meta(seeds=[1, 2]), "2 seeds, 3 returns and 3 episode lengths"),
    ("frame size vs meta", _frames_resized, "frames are 8x20 but the metadata says 16x20"),
    ("malformed field", _with_meta(frame_stack="3"), "field 'frame_stack'"),
    ("missing field", _with_meta(env_id=None), "field 'env_id'"),
    ("wrong kind", _with_meta(kind="something-else"), "not a 'vgaifoso.demo-video' file"),
]


@pytest.mark.parametrize("damage,phrase", [c[1:] for c in VIDEO_ERRORS], ids=[c[0] for c in VIDEO_ERRORS])
def test_load_video_refuses(saved: tuple[Path, DemoVideo, ExpertStates],
                            damage: Callable[[Path], None], phrase: str) -> None:
    path = saved[0]
    damage(path)
    with pytest.raises(DemoError) as exc:
        load_demo_video(path)
    message = str(exc.value)
    assert phrase in message
    assert str(path) in message
    assert "\n" not in message


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DemoError, match=r"does not exist.*vgaifoso demos record"):
        load_demo_video(tmp_path / "nope.npz")
    video = make_video()
    save_demos(tmp_path / "v.npz", video)  # no states written
    with pytest.raises(DemoError, match=r"expert-states file .*v\.expert-states\.npz does not exist"):
        load_expert_states(tmp_path / "v.npz", video, StatesPurpose.GAIFO_PRIVILEGED)


def test_states_file_given_as_video(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    with pytest.raises(DemoError, match=r"is an expert-states file, not a demo video.*pend\.npz"):
        load_demo_video(states_path_for(saved[0]))


EXPECT_ERRORS = [
    ("env id", {"id": "Hopper-v5"},
     f"was recorded for {ENV} but this run is on Hopper-v5: record demos for Hopper-v5 with "
     "`vgaifoso demos record --env Hopper-v5"),
    ("frame size", {"frame_height": 64, "frame_width": 64}, "has 16x20 frames but this run renders 64x64"),
    ("frame stack", {"frame_stack": 4}, "recorded with frame stack 3 but this run uses 4"),
]


@pytest.mark.parametrize("override,phrase", [c[1:] for c in EXPECT_ERRORS], ids=[c[0] for c in EXPECT_ERRORS])
def test_load_video_refuses_another_setup(saved: tuple[Path, DemoVideo, ExpertStates],
                                          override: dict[str, Any], phrase: str) -> None:
    with pytest.raises(DemoError) as exc:
        load_demo_video(saved[0], expect=env_config(**override))
    assert phrase in str(exc.value) and str(saved[0]) in str(exc.value)


def test_states_of_another_recording_refused(tmp_path: Path) -> None:
    a, b = make_video(seed=1), make_video(seed=2)  # same env and lengths, other frames
    pa = save_demos(tmp_path / "a.npz", a, make_states(a))
    pb = save_demos(tmp_path / "b.npz", b, make_states(b))
    va, vb = load_demo_video(pa), load_demo_video(pb)
    with pytest.raises(DemoError, match=r"belongs to another recording .*frame checksums differ"):
        load_expert_states(states_path_for(pb), va, StatesPurpose.GAIFO_PRIVILEGED)
    c = make_video(lengths=(5, 2, 4), seed=1)
    with pytest.raises(DemoError, match=r"belongs to another recording .*episodes"):
        load_expert_states(pa, c, StatesPurpose.GAIFO_PRIVILEGED)
    d = make_video(env_id="Hopper-v5", seed=1)
    with pytest.raises(DemoError, match=r"belongs to another recording .*\(states of InvertedPendulum-v5, "
                                        r"video of Hopper-v5\)"):
        load_expert_states(pa, d, StatesPurpose.GAIFO_PRIVILEGED)
    assert load_expert_states(pb, vb, StatesPurpose.GAIFO_PRIVILEGED).states.shape == (11, 4)


STATES_ERRORS: list[tuple[str, Callable[[Path], None], str]] = [
    ("truncated", _truncate, "is corrupt or truncated"),
    ("garbage", _garbage, "is corrupt or truncated"),
    ("schema version", _with_meta(schema_version=7), "schema version 7"),
    ("extra array", _add_array("actions"), "must hold exactly the arrays ['meta', 'states']"),
    ("checksum", _with_meta(states_sha256="0" * 64), "fails its checksum"),
    ("wrong kind", _with_meta(kind="vgaifoso.demo-video"), "not a 'vgaifoso.expert-states' file"),
]


@pytest.mark.parametrize("damage,phrase", [c[1:] for c in STATES_ERRORS], ids=[c[0] for c in STATES_ERRORS])
def test_load_states_refuses(saved: tuple[Path, DemoVideo, ExpertStates],
                             damage: Callable[[Path], None], phrase: str) -> None:
    path, video, _ = saved
    spath = states_path_for(path)
    damage(spath)
    with pytest.raises(DemoError) as exc:
        load_expert_states(path, video, StatesPurpose.OBSERVER_ANALYSIS)
    assert phrase in str(exc.value) and str(spath) in str(exc.value)


def test_states_purpose_is_required(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    assert {p.name for p in StatesPurpose} == {"GAIFO_PRIVILEGED", "OBSERVER_ANALYSIS"}
    with pytest.raises(TypeError, match="StatesPurpose"):
        load_expert_states(saved[0], saved[1], "gaifo")  # type: ignore[arg-type]


def test_no_pickle_in_either_file(saved: tuple[Path, DemoVideo, ExpertStates]) -> None:
    """Both files load with allow_pickle=False and hold no object arrays."""
    for p in (saved[0], states_path_for(saved[0])):
        for arr in read_raw(p).values():
            assert arr.dtype != object
