"""Image headers read without decoding (bamf_jax.io.images) agree with what OpenCV decodes, and
every damaged file is named with what is wrong; bag image messages are checked from their bytes."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from bamf_jax.io.images import (
    check_image_file,
    check_image_files,
    header_of_bytes,
    read_header,
)


def _write(path, arr):
    assert cv2.imwrite(str(path), arr)
    return path


@pytest.mark.parametrize("ext", [".png", ".jpg", ".pgm", ".bmp", ".tif"])
@pytest.mark.parametrize("channels", [1, 3])
def test_header_agrees_with_the_decoder(tmp_path, rng, ext, channels):
    shape = (24, 40) if channels == 1 else (24, 40, 3)
    if ext == ".pgm" and channels == 3:
        ext = ".ppm"
    p = _write(tmp_path / f"x{ext}", rng.integers(0, 255, shape, dtype=np.uint8))
    h = read_header(p)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert (h.width, h.height) == (img.shape[1], img.shape[0]) == (40, 24)
    assert h.channels == (1 if img.ndim == 2 else img.shape[2]) and h.bit_depth == 8
    assert header_of_bytes(p.read_bytes()) == h
    assert check_image_file(p, (40, 24)) == h


def test_png_colour_types_and_bit_depths(tmp_path):
    from PIL import Image

    for mode, channels in (("L", 1), ("P", 3), ("LA", 4), ("RGBA", 4), ("1", 1)):
        p = tmp_path / f"{mode}.png"
        Image.new(mode, (8, 6)).save(p)
        h = read_header(p)
        assert (h.size, h.channels, h.bit_depth) == ((8, 6), channels, 8), mode
        assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    p = _write(tmp_path / "16.png", np.zeros((6, 8), np.uint16))
    assert read_header(p).bit_depth == 16
    with pytest.raises(ValueError, match=r"16\.png: 16-bit PNG, but the loader reads 8-bit images only"):
        check_image_file(p, (8, 6))


def test_damaged_files_are_named_with_what_is_wrong(tmp_path, rng):
    good = _write(tmp_path / "good.png", rng.integers(0, 255, (24, 40), dtype=np.uint8)).read_bytes()
    jpg = _write(tmp_path / "good.jpg", rng.integers(0, 255, (24, 40), dtype=np.uint8)).read_bytes()
    crc = bytearray(good)
    crc[23] ^= 0xFF  # the height's low byte: the IHDR CRC no longer matches
    cases = {
        "empty.png": (b"", r"empty file \(0 bytes\)"),
        "signature.png": (good[:5], r"truncated or corrupt PNG signature \(5 bytes\)"),
        "header.png": (good[:20], r"truncated PNG \(20 bytes, the header alone is 33\)"),
        "half.png": (good[: len(good) // 2], r"truncated PNG \(\d+ bytes, no IEND chunk at the end\)"),
        "crc.png": (bytes(crc), r"corrupt PNG: the IHDR chunk's CRC does not match"),
        "half.jpg": (jpg[: len(jpg) // 2], r"truncated JPEG \(\d+ bytes, no end-of-image marker\)"),
        "soi.jpg": (jpg[:10], r"truncated JPEG \(10 bytes, no frame header"),
        "noise.png": (rng.bytes(256), r"not a decodable image"),
    }
    for name, (data, why) in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ValueError, match=rf"{name}: {why}"):
            check_image_file(p, (40, 24))
    with pytest.raises(ValueError, match=r"good\.png: image size 40x24 does not match the calibration's 512x512 "
                                         r"\(cam\.yaml, cam0\.resolution\)"):
        check_image_file(tmp_path / "good.png", (512, 512), "cam.yaml, cam0.resolution")
    with pytest.raises(ValueError, match=r"nope\.png: cannot read"):
        check_image_file(tmp_path / "nope.png", (40, 24))


def test_checking_headers_reads_a_few_bytes_and_decodes_nothing(tmp_path, rng, monkeypatch):
    """300 PNGs of 256x256: the check decodes none of them (OpenCV's decoders are disabled) and
    reads a bounded number of bytes of each (the header and the tail), a small share of the
    files; what used to be a timed test (``benchmarks``, not tests, measure speed)."""
    from bamf_jax.io import images

    img = rng.integers(0, 255, (256, 256), dtype=np.uint8)
    paths = [_write(tmp_path / f"{k}.png", img) for k in range(300)]
    read = []
    real = images._Bytes.read

    def counted(self, offset, n):
        b = real(self, offset, n)
        read.append(len(b))
        return b

    def no_decoding(*a, **k):
        raise AssertionError("the header check decoded an image")

    monkeypatch.setattr(images._Bytes, "read", counted)
    monkeypatch.setattr(cv2, "imread", no_decoding)
    monkeypatch.setattr(cv2, "imdecode", no_decoding)
    assert check_image_files(paths, (256, 256)) == 300
    total = sum(p.stat().st_size for p in paths)
    assert max(read) <= images._TAIL and sum(read) <= 300 * 128, (max(read), sum(read))  # ~100 bytes a file
    assert sum(read) < 0.05 * total, (sum(read), total)


# ---------------------------------------------------------------------------------------------
# bag image messages, from their serialized bytes
# ---------------------------------------------------------------------------------------------
def _messages():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    hdr = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="cam0")

    def image(w, h, enc="mono8", data=None):
        ch = 3 if enc in ("bgr8", "rgb8") else 1
        m = T["sensor_msgs/msg/Image"](header=hdr, height=h, width=w, encoding=enc, is_bigendian=0, step=w * ch,
                                       data=np.zeros(w * h * ch, np.uint8) if data is None else data)
        return store.serialize_ros1(m, "sensor_msgs/msg/Image")

    def compressed(png: bytes):
        m = T["sensor_msgs/msg/CompressedImage"](header=hdr, format="mono8; png compressed",
                                                 data=np.frombuffer(png, np.uint8))
        return store.serialize_ros1(m, "sensor_msgs/msg/CompressedImage")

    return image, compressed


def test_bag_image_messages_are_checked_from_their_bytes():
    from bamf_jax.io.bag import _check_image_message

    image, compressed = _messages()
    IMG, CMP = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
    where = "x.bag: /cam0/image_raw frame 1000000002"
    _check_image_message(image(16, 12), IMG, (16, 12), where)
    _check_image_message(image(16, 12, "bgr8"), IMG, (16, 12), where)
    with pytest.raises(ValueError, match=rf"{where}: image size 32x12 does not match the calibration's 16x12"):
        _check_image_message(image(32, 12), IMG, (16, 12), where)
    with pytest.raises(ValueError, match=r"unsupported image encoding 'mono16'"):
        _check_image_message(image(16, 12, "mono16"), IMG, (16, 12), where)
    with pytest.raises(ValueError, match=r"truncated or inconsistent Image: step 16, 100 data bytes declared"):
        _check_image_message(image(16, 12, data=np.zeros(100, np.uint8)), IMG, (16, 12), where)
    raw = bytes(image(16, 12))
    with pytest.raises(ValueError, match=r"truncated Image message \(20 bytes\)"):
        _check_image_message(raw[:20], IMG, (16, 12), where)
    _, png = cv2.imencode(".png", np.zeros((12, 16), np.uint8))
    png = png.tobytes()
    _check_image_message(compressed(png), CMP, (16, 12), where)
    with pytest.raises(ValueError, match=r"CompressedImage \(format 'mono8; png compressed'\): truncated PNG"):
        _check_image_message(compressed(png[: len(png) // 2]), CMP, (16, 12), where)
    with pytest.raises(ValueError, match=r"image size 16x12 does not match the calibration's 32x24"):
        _check_image_message(compressed(png), CMP, (32, 24), where)
    cut = bytes(compressed(png))
    with pytest.raises(ValueError, match=r"truncated CompressedImage"):
        _check_image_message(cut[:-10], CMP, (16, 12), where)
