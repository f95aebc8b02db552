"""Clips from video: resampling to 15 FPS by presentation time, clip cutting, streaming, bad files,
and the paper's preprocessing against torchvision's Kinetics transforms."""
from fractions import Fraction

import numpy as np
import pytest
import torch

from madri_core.ingest.clips import (ClipSpec, VideoError, clip_windows, frame_times, iter_frames, load_clip_frames,
                                     resample, stream_clips)
from madri_core.ingest.preprocess import Preprocess

from .videos import index_of, write_video


def expected_ticks(nominal: np.ndarray, fps: float = 15.0) -> np.ndarray:
    """The latest source frame at or before each tick t0 + k/fps, from the times the frames were written at."""
    n = int(np.floor((nominal[-1] - nominal[0]) * fps + 1e-9)) + 1
    ticks = nominal[0] + np.arange(n) / fps
    return np.array([np.flatnonzero(nominal <= t + 1e-9)[-1] for t in ticks])


def decoded_indices(path) -> np.ndarray:
    return np.array([index_of(f.to_ndarray(format="rgb24")) for _, f in iter_frames(path)])


@pytest.mark.parametrize("fps,codec,ext,tb", [
    (25, "libx264", "mp4", Fraction(1, 90000)),
    (30, "libx264", "mp4", Fraction(1, 90000)),
    (60, "libx264", "mp4", Fraction(1, 90000)),
    (30, "mpeg4", "avi", Fraction(1, 30)),
    (30, "libvpx-vp9", "mkv", Fraction(1, 1000)),  # MKV rounds stamps to the millisecond
    (60, "libx264", "mov", Fraction(1, 90000)),
])
def test_constant_rate_videos_give_the_right_frame_at_every_tick(tmp_path, fps, codec, ext, tb):
    nominal = np.arange(61) / fps
    path = write_video(tmp_path / f"v.{ext}", nominal, codec, time_base=tb if ext != "avi" else Fraction(1, fps))
    times = frame_times(path)
    assert len(times) == len(nominal)
    ticks = resample(times, 15)
    np.testing.assert_array_equal(ticks, expected_ticks(nominal))
    # and the frame decoded at each tick really is that source frame (its grey level says so)
    shown = decoded_indices(path)[ticks]
    np.testing.assert_array_equal(shown, expected_ticks(nominal))


def test_variable_rate_video(tmp_path):
    rng = np.random.default_rng(3)
    t, nominal = 0.0, []
    while len(nominal) < 50:
        if all(abs(t - k / 15) > 0.004 for k in range(int(t * 15) - 1, int(t * 15) + 2)) or t == 0:
            nominal.append(t)
        t += rng.uniform(0.02, 0.12)  # 8 to 50 FPS, irregular
    nominal = np.array(nominal)
    path = write_video(tmp_path / "vfr.mp4", nominal, time_base=Fraction(1, 90000))
    ticks = resample(frame_times(path), 15)
    np.testing.assert_array_equal(ticks, expected_ticks(nominal))
    assert (np.diff(ticks) == 0).any() and (np.diff(ticks) > 1).any()  # frames repeated and frames skipped


def test_clip_windows_stride_and_partial_clips():
    spec = ClipSpec(length=32, stride=32, partial="drop")
    w = clip_windows(100, spec)
    assert [int(c[0]) for c in w] == [0, 32, 64] and all(len(c) == 32 for c in w)
    pad = clip_windows(100, ClipSpec(32, 32, partial="pad"))
    assert len(pad) == 4 and pad[-1][0] == 96 and (pad[-1][4:] == 99).all()  # 96..99 then the last tick repeated
    over = clip_windows(100, ClipSpec(32, 16))
    assert [int(c[0]) for c in over] == [0, 16, 32, 48, 64]
    assert clip_windows(20, spec) == [] and len(clip_windows(20, ClipSpec(32, 32, partial="pad"))) == 1


@pytest.mark.parametrize("partial", ["drop", "pad"])
def test_streaming_clips_equal_file_clips_and_hold_few_frames(tmp_path, partial):
    nominal = np.arange(150) / 30
    path = write_video(tmp_path / "v.mp4", nominal, time_base=Fraction(1, 90000))
    spec = ClipSpec(32, 16, 15, partial)
    ticks = resample(frame_times(path), 15)
    file_clips = [ticks[w] for w in clip_windows(len(ticks), spec)]
    read = []

    def frames():  # a live source: counts what it has handed out
        for t, f in iter_frames(path):
            read.append(t)
            yield t, index_of(f.to_ndarray(format="rgb24"))
    got = []
    for start, clip in stream_clips(frames(), spec):
        got.append(np.array(clip))
        if len(got) == 1:
            first_read = len(read)
    assert len(got) == len(file_clips)
    for a, b in zip(got, file_clips):
        np.testing.assert_array_equal(a, b)
    assert first_read <= 2 * 32 + 2  # the first clip comes out long before the video ends (30 -> 15 FPS)
    # and the file path gives the same pixels
    decoded = list(load_clip_frames(path, file_clips))
    assert [index_of(c[0]) for c in decoded] == [int(c[0]) for c in file_clips]


def test_truncated_and_junk_videos_name_the_file(tmp_path):
    good = write_video(tmp_path / "good.mp4", np.arange(60) / 30)
    cut = tmp_path / "truncated.mp4"
    cut.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 3])
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    for bad in (cut, junk, tmp_path / "missing.mp4"):
        with pytest.raises(VideoError, match=bad.name):
            frame_times(bad)


def test_preprocessing_equals_torchvision_kinetics_transforms():
    from torchvision.models.video import Swin3D_T_Weights
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (32, 180, 320, 3), dtype=np.uint8)
    ours = Preprocess()(frames)
    ref = Swin3D_T_Weights.KINETICS400_V1.transforms()(torch.from_numpy(frames).permute(0, 3, 1, 2))
    assert ours.shape == ref.shape == (3, 32, 224, 224)
    # torchvision resizes the uint8 frames before converting; the paper's order converts first: the two
    # differ by the rounding of the resized uint8 values (<= 0.5/255 before normalisation)
    diff = (ours - ref).abs()
    assert diff.max() <= 0.51 / 255 / min((0.229, 0.224, 0.225)) + 1e-6
    assert diff.mean() < 0.005
    assert ours.min() < -1.5  # negative values survive: no clamping after normalisation


def test_preprocessing_sizes_are_parameters():
    frames = np.zeros((32, 144, 192, 3), np.uint8)
    x = Preprocess(resize=128, crop=112, frames_kept=16)(frames)
    assert x.shape == (3, 16, 112, 112)
    g = Preprocess(64, 64, 8, grayscale=True, normalize=False)(np.full((32, 72, 96, 3), 255, np.uint8))
    assert g.shape == (1, 8, 64, 64) and torch.allclose(g, torch.ones_like(g), atol=1e-5)


def moving_video(path, codec: str, n: int = 90, size=(96, 72)) -> "Path":
    """Textured frames that move, encoded with the codec's inter-frame prediction (B-frames for x264): what
    FFmpeg's frame threading reorders and what a wrong threaded decode would get wrong."""
    import av
    rng = np.random.default_rng(1)
    texture = rng.integers(0, 256, (size[1] * 2, size[0] * 2, 3), dtype=np.uint8)
    with av.open(str(path), mode="w") as c:
        s = c.add_stream(codec, rate=30)
        s.width, s.height, s.pix_fmt = size[0], size[1], "yuv420p"
        for i in range(n):
            y, x = (i * 2) % size[1], (i * 3) % size[0]
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(texture[y:y + size[1], x:x + size[0]]),
                                                         format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.mark.parametrize("codec,ext", [("libx264", "mp4"), ("mpeg4", "avi"), ("libvpx-vp9", "mkv")])
def test_threaded_decoding_gives_the_same_frames_and_times(tmp_path, monkeypatch, codec, ext, smoke):
    from madri_core.ingest import clips
    paths = [moving_video(tmp_path / f"v.{ext}", codec)] + sorted(smoke.glob("episodes/*/video.mp4"))[:1]
    for path in paths:
        got = {}
        for mode in ("SLICE", "AUTO"):
            monkeypatch.setattr(clips, "THREAD_TYPE", mode)
            got[mode] = [(t, f.to_ndarray(format="rgb24")) for t, f in iter_frames(path)]
        (a, b) = got.values()
        assert len(a) == len(b) > 30
        assert [t for t, _ in a] == [t for t, _ in b]
        assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(a, b))
        assert not all(np.array_equal(a[0][1], f) for _, f in a)  # the frames differ: a real test of the decoder


def test_preprocessing_resizes_the_same_values_as_the_channels_last_view(monkeypatch):
    """The frames are laid out C H W before the resize (faster); the values must be those of the resize on the
    permuted (channels-last) view the suite used before, to the bit, or every cached feature would move."""
    from madri_core.ingest import preprocess
    rng = np.random.default_rng(2)
    for shape, pre in [((32, 144, 192, 3), Preprocess(128, 112, 16)), ((32, 180, 320, 3), Preprocess()),
                       ((32, 72, 96, 3), Preprocess(64, 64, 16, grayscale=True, normalize=False))]:
        frames = rng.integers(0, 256, shape, dtype=np.uint8)
        got = {}
        for chw in (False, True):
            monkeypatch.setattr(preprocess, "CHW_RESIZE", chw)
            got[chw] = pre(frames, offset=(1, -2))
        assert torch.equal(got[False], got[True]) and got[True].is_contiguous()


def test_prefetch_keeps_order_raises_where_the_producer_failed_and_stops_with_the_consumer():
    import threading
    import time as _time

    from madri_core.ingest.clips import prefetch
    assert list(prefetch(iter(range(100)), depth=3)) == list(range(100))
    assert list(prefetch(iter([]))) == []

    def failing():
        yield from range(5)
        raise VideoError("p3_t02/video.mp4: ends before frame 40")

    seen = []
    with pytest.raises(VideoError, match="p3_t02"):
        for x in prefetch(failing(), depth=2):
            seen.append(x)
    assert seen == [0, 1, 2, 3, 4]  # every item before the failure, then the producer's own error

    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    for x in prefetch(endless(), depth=4):
        if x == 10:
            break
    _time.sleep(0.2)
    n = len(produced)
    _time.sleep(0.2)
    assert len(produced) == n <= 10 + 4 + 2  # the producer stopped, at most a queue ahead
    assert not any(t.name == "madri-prefetch" for t in threading.enumerate())
