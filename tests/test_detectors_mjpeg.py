"""MJPEG with capture time stamps: the part parser, the reader against the SITL server over
loopback, OpenCV still reading the stamped stream, and the flight side's use of the stamp."""

import asyncio
import math
import socket

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aircap.detectors.mjpeg import MjpegParser, MjpegSource, boundary_of, open_source
from aircap.detectors.sources import Frame, FrameSource, SourceConfig

B = b"aircapframe"
IMG = np.full((48, 64, 3), 120, np.uint8)
IMG[10:30, 20:40] = (0, 0, 255)
JPG = cv2.imencode(".jpg", IMG)[1].tobytes()


def _part(body=JPG, stamp=None, length=True, extra=b""):
    h = b"--" + B + b"\r\nContent-Type: image/jpeg\r\n"
    if length:
        h += b"Content-Length: " + str(len(body)).encode() + b"\r\n"
    if stamp is not None:
        h += b"X-Timestamp: " + str(stamp).encode() + b"\r\n"
    return h + extra + b"\r\n" + body + b"\r\n"


def _feed_in_chunks(p, data, sizes):
    out, i, k = [], 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        out += p.feed(data[i : i + n])
        i, k = i + n, k + 1
    return out


# ---------------------------------------------------------------- parser (pure)
def test_boundary_of_content_types():
    assert boundary_of("multipart/x-mixed-replace; boundary=aircapframe") == B
    assert boundary_of('multipart/x-mixed-replace;boundary="--x y"') == b"--x y"
    assert boundary_of("image/jpeg") is None
    assert boundary_of("multipart/x-mixed-replace") is None


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 700), min_size=1, max_size=6))
def test_parser_any_split_gives_the_same_parts(sizes):
    stream = _part(stamp=12.5) + _part(length=False) + _part(stamp="3.25e1")
    p = MjpegParser(B)
    parts = _feed_in_chunks(p, stream, sizes) + p.feed(b"--" + B + b"\r\n")  # ends the 3rd
    assert [x.body for x in parts] == [JPG, JPG, JPG]
    st_ = [x.stamp_s for x in parts]
    assert st_[0] == 12.5 and math.isnan(st_[1]) and st_[2] == 32.5
    assert p.counters["malformed"] == p.counters["not_jpeg"] == p.counters["skipped_bytes"] == 0


def test_parser_drops_and_counts_malformed_parts_and_resyncs():
    p = MjpegParser(B)
    stream = (
        b"garbage before the first boundary"
        + _part(stamp=1.0)
        + _part(stamp="nan")  # a stamp that is no number: the frame stays, without stamp
        + _part(stamp="soon")
        + b"--"
        + B
        + b"\r\nContent-Length: -5\r\n\r\nxx\r\n"  # bad length
        + b"--"
        + B
        + b"\r\nContent-Length: abc\r\n\r\nxx\r\n"  # no number
        + _part(body=b"not a jpeg at all")  # wrong content
        + _part(body=JPG[: len(JPG) // 2])  # a cut JPEG (no EOI)
        + _part(stamp=2.0)
        + _part(stamp=3.0)
    )
    parts = p.feed(stream)
    stamps = [x.stamp_s for x in parts]
    assert len(parts) == 5 and stamps[0] == 1.0 and stamps[-2:] == [2.0, 3.0]
    assert math.isnan(stamps[1]) and math.isnan(stamps[2])
    assert p.counters["malformed"] == 2 and p.counters["not_jpeg"] == 2
    assert p.counters["skipped_bytes"] > 0  # the leading garbage and the bad parts' bodies


def test_parser_bounded_and_truncated():
    p = MjpegParser(B, max_part_bytes=4096, max_header_bytes=256)
    assert p.feed(b"--" + B + b"\r\n" + b"X-Junk: y\r\n" * 100) == []  # headers never end
    assert p.counters["malformed"] == 1 and len(p._buf) < 300
    assert p.feed(b"\x00" * 20000) == []  # no boundary at all: only a short tail is kept
    assert len(p._buf) < len(B) + 2
    big = b"\xff\xd8" + b"\x00" * 9000 + b"\xff\xd9"
    assert p.feed(_part(body=big)) == []  # longer than max_part_bytes
    assert p.counters["malformed"] == 2
    got = p.feed(_part(stamp=7.0))
    assert [x.stamp_s for x in got] == [7.0]  # resynchronised on the next boundary
    p.feed(_part(stamp=8.0)[:60])  # the stream ends inside a part
    p.close()
    assert p.counters["truncated"] == 1


# ---------------------------------------------------------------- reader over loopback
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(src, pred, srv=None, img=None, t=None, tries=100):
    """Poll the reader (bounded: tries x 30 ms), publishing a frame each round."""

    async def go():
        for k in range(tries):
            if srv is not None:
                srv.publish(0, img, t + 0.1 * k if t is not None else math.nan)
            await asyncio.sleep(0.03)
            f = src.latest()
            if f is not None and pred(f):
                return f
        return None

    return go()


def test_reader_gets_frames_and_stamps_from_the_sitl_server():
    from aircap.sim_sitl.mjpeg import MjpegServer

    async def main():
        srv = MjpegServer()
        await srv.start()
        src = MjpegSource(SourceConfig(srv.url(0), reconnect_s=0.1)).start()
        try:
            f = await _wait(src, lambda f: math.isfinite(f.stamp_s), srv, IMG, 100.0)
            g = await _wait(src, lambda f: math.isnan(f.stamp_s), srv, IMG, None)  # no header
        finally:
            src.stop()
            await srv.close()
        return f, g, src

    f, g, src = asyncio.run(main())
    assert isinstance(f, Frame) and f.image.shape == IMG.shape
    assert 100.0 <= f.stamp_s < 110.0 and abs(f.stamp_s * 10 - round(f.stamp_s * 10)) < 1e-6
    assert np.abs(f.image.astype(int) - IMG).mean() < 5  # the JPEG decoded
    assert g is not None and math.isnan(g.stamp_s)
    assert src.counters["stamped"] >= 1 and src.counters["frames"] > src.counters["stamped"]


def test_reader_reconnects_after_the_server_restarts_and_reports_http_errors():
    from aircap.sim_sitl.mjpeg import MjpegServer

    port = _free_port()

    async def main():
        srv = MjpegServer(port=port)
        await srv.start()
        src = MjpegSource(SourceConfig(f"http://127.0.0.1:{port}/cam/0", reconnect_s=0.05))
        src.start()
        bad = MjpegSource(SourceConfig(f"http://127.0.0.1:{port}/nothing", reconnect_s=0.05))
        bad.start()
        try:
            a = await _wait(src, lambda f: f.stamp_s >= 1.0, srv, IMG, 1.0)
            bad_error = bad.error  # while the server is up: it refused the path
            await srv.close()  # the server goes away: its streams end
            srv = MjpegServer(port=port)
            await srv.start()
            b = await _wait(src, lambda f: f.stamp_s >= 50.0, srv, IMG, 50.0, tries=200)
        finally:
            src.stop()
            bad.stop()
            await srv.close()
        return a, b, src, bad, bad_error

    a, b, src, bad, bad_error = asyncio.run(main())
    assert a is not None and b is not None, src.error
    assert src.counters["reconnects"] >= 1
    assert bad.latest() is None and "HTTP 404" in (bad_error or "")
    assert bad.counters["reconnects"] >= 1


def test_stamped_stream_still_read_by_opencv():
    from aircap.sim_sitl.mjpeg import MjpegServer

    async def main():
        srv = MjpegServer()
        await srv.start()
        src = FrameSource(SourceConfig(srv.url(0), reconnect_s=0.2)).start()
        try:
            return await _wait(src, lambda f: True, srv, IMG, 5.0)
        finally:
            src.stop(0.2)  # OpenCV's read cannot be woken: the server's close ends it
            await srv.close()

    f = asyncio.run(main())
    assert f is not None and f.image.shape == IMG.shape and math.isnan(f.stamp_s)


def test_open_source_picks_the_reader():
    assert isinstance(open_source(SourceConfig("http://127.0.0.1:1/cam/0")), MjpegSource)
    for url in ("0", "clip.mp4", "rtsp://10.0.0.2/s", "udp://@0.0.0.0:11111"):
        assert isinstance(open_source(SourceConfig(url)), FrameSource)
    with pytest.raises(ValueError, match="http"):
        MjpegSource(SourceConfig("rtsp://x"))


# ---------------------------------------------------------------- flight side: which time
def test_frame_time_uses_the_stamp_in_the_flight_clock_only():
    from aircap.flight.detector_source import DetectorConfig, DetectorCore

    core = DetectorCore(1, DetectorConfig(camera="x", frame_latency_s=0.08))
    assert core.frame_time(50.0, 49.87) == 49.87  # stamped: capture time
    assert core.frame_time(50.0, math.nan) == pytest.approx(49.92)  # no stamp: arrival - lat
    assert core.frame_time(50.0, 1.7e9) == pytest.approx(49.92)  # another clock (epoch)
    assert core.frame_time(50.0, 40.0) == pytest.approx(49.92)  # older than the history
    assert core.counters["stamped"] == 1 and core.counters["foreign_stamps"] == 2
    arr = DetectorCore(1, DetectorConfig(camera="x", frame_latency_s=0.08, frame_stamps="arrival"))
    assert arr.frame_time(50.0, 49.87) == pytest.approx(49.92)
    with pytest.raises(ValueError, match="frame_stamps"):
        DetectorConfig(camera="x", frame_stamps="header")
