"""PFM, KITTI PNG, image and calib.txt readers: round trips, known bytes, every error."""

import struct
import zlib

import numpy as np
import pytest
import torch
from focused_stereo.data.io import (
    read_image,
    read_kitti_disparity,
    read_middlebury_calibration,
    read_pfm,
    write_kitti_disparity,
    write_pfm,
)
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

finite_or_inf = st.floats(-1e6, 1e6, width=32) | st.just(float("inf"))


@given(
    data=arrays(
        np.float32,
        st.tuples(st.sampled_from([1, 3]), st.integers(1, 9), st.integers(1, 9)),
        elements=finite_or_inf,
    ),
    byteorder=st.sampled_from(["little", "big"]),
)
def test_pfm_round_trip(tmp_path_factory, data, byteorder):
    path = tmp_path_factory.mktemp("pfm") / "x.pfm"
    write_pfm(path, data, byteorder=byteorder)
    back = read_pfm(path)
    assert back.dtype == torch.float32 and back.shape == data.shape
    np.testing.assert_array_equal(back.numpy(), data)  # inf compares equal to inf


def test_pfm_known_bytes_big_endian_rows_bottom_to_top(tmp_path):
    # width and height on separate lines, as some writers do; scale > 0 means big-endian
    rows_bottom_first = [[1.0, 2.0, 3.0], [4.0, 5.0, float("inf")]]
    payload = b"".join(struct.pack(">3f", *row) for row in rows_bottom_first)
    path = tmp_path / "known.pfm"
    path.write_bytes(b"Pf\n3\n2\n1.0\n" + payload)
    np.testing.assert_array_equal(read_pfm(path)[0].numpy(), [[4, 5, np.inf], [1, 2, 3]])


def test_pfm_known_bytes_little_endian_colour(tmp_path):
    pixels = [(0.5, 1.5, 2.5), (3.5, 4.5, 5.5)]  # one row of two RGB pixels
    payload = b"".join(struct.pack("<3f", *p) for p in pixels)
    path = tmp_path / "rgb.pfm"
    path.write_bytes(b"PF 2 1 -1.0\n" + payload)
    image = read_pfm(path)
    assert image.shape == (3, 1, 2)
    np.testing.assert_array_equal(image[:, 0, 1].numpy(), [3.5, 4.5, 5.5])


@pytest.mark.parametrize(
    "header",
    [
        b"Pf\r\n2 1\r\n-1.0\r\n",  # CRLF line ends
        b"Pf \n2  1 \n-1.0 \n",  # trailing spaces before each line end
        b"Pf\n2\t1\n-1.0\n",  # a tab
        b"Pf\r2 1\r-1.0\r",  # CR line ends
        b"Pf 2 1 -1.0 ",  # one line, ended by a space
    ],
    ids=["crlf", "trailing-spaces", "tab", "cr", "one-line"],
)
def test_pfm_known_bytes_header_whitespace(tmp_path, header):
    # the data start where the header's whitespace ends, not one byte into it (values ~1e-44)
    path = tmp_path / "spaced.pfm"
    path.write_bytes(header + struct.pack("<2f", 1.5, -2.5))
    np.testing.assert_array_equal(read_pfm(path).numpy(), [[[1.5, -2.5]]])


@pytest.mark.parametrize("first", [0x0A, 0x0D, 0x20, 0x09], ids=["lf", "cr", "space", "tab"])
@pytest.mark.parametrize(
    "header",
    [b"Pf\r2 1\r-1.0\r", b"Pf\n2 1\n-1.0\n", b"Pf\r\n2 1\r\n-1.0\r\n", b"Pf 2 1 -1.0 ",
     b"Pf 2 1 -1.0\n", b"Pf \n2  1 \n-1.0 \n"],
    ids=["cr", "lf", "crlf", "one-line-space", "one-line-lf", "trailing-spaces"],
)
def test_pfm_data_starting_with_a_whitespace_byte(tmp_path, header, first):
    # "\r" then 0x0a was read as a "\r\n" line end, and "-1.0 " then 0x0a as " \n": the file
    # was refused as truncated, though the format ends the header with one whitespace byte
    payload = bytes([first]) + b"\x00\xc0\x3f" + struct.pack("<f", -2.5)
    path = tmp_path / "white.pfm"
    path.write_bytes(header + payload)
    np.testing.assert_array_equal(read_pfm(path).numpy().ravel(), np.frombuffer(payload, "<f4"))


def test_write_pfm_accepts_tensors_and_2d(tmp_path):
    data = torch.arange(12, dtype=torch.float64).reshape(3, 4)
    write_pfm(tmp_path / "t.pfm", data)
    assert read_pfm(tmp_path / "t.pfm").shape == (1, 3, 4)
    with pytest.raises(ValueError, match="PFM data must be"):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="byteorder"):
        write_pfm(tmp_path / "bad.pfm", data, byteorder="middle")


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"P6\n2 2\n-1\n" + bytes(16), "not a PFM file"),
        (b"Pf\n2 x\n-1\n" + bytes(16), "must be integers"),
        (b"Pf\n+2 2\n-1\n" + bytes(16), "must be integers"),
        (b"Pf\n1_0 1\n-1\n" + bytes(40), "must be integers"),
        (b"Pf\n0 2\n-1\n", "must be positive"),
        (b"Pf\n2 2\nabc\n" + bytes(16), "scale must be a number"),
        (b"Pf\n2 2\n0.0\n" + bytes(16), "non-zero"),
        (b"Pf\n2 2\n-1\n" + bytes(15), "truncated"),
        (b"Pf\n2 2\n-1\n" + bytes(17), "does not match"),  # one byte too many
        (b"PF\n2 2\n-1\n" + bytes(16), "truncated"),  # colour needs 3x the data
        (b"Pf\n1 1\n-1\n" + bytes(8), "does not match"),
        # a CRLF header cut short by a byte or two: the data would be read one byte early
        (b"Pf\r\n2 2\r\n-1\r\n" + bytes(15), "truncated"),
        (b"Pf\r\n2 2\r\n-1\r\n" + bytes(14), "truncated"),
        (b"Pf\n2 2\n-1 \n" + bytes(15), "truncated"),
        (b"Pf\n2 2\n-1\n\n" + bytes(16), "does not match"),  # a blank line: not a PFM
        (b"Pf 2 2 -1\t" + bytes(17), "does not match"),
        (b"Pf\n2", "header is incomplete"),
        (b"", "header is incomplete"),
    ],
)
def test_pfm_malformed_names_file_and_problem(tmp_path, content, problem):
    path = tmp_path / "broken.pfm"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=problem) as info:
        read_pfm(path)
    assert str(path) in str(info.value)


@given(
    raw=arrays(
        np.int64, st.tuples(st.integers(1, 8), st.integers(1, 8)), elements=st.integers(0, 65535)
    ),
    as_3d=st.booleans(),
)
def test_kitti_round_trip(tmp_path_factory, raw, as_3d):
    path = tmp_path_factory.mktemp("kitti") / "d.png"
    disparity = raw / 256.0
    valid = raw > 0
    write_kitti_disparity(path, disparity[None] if as_3d else disparity, valid)
    back, back_valid = read_kitti_disparity(path)
    assert back.shape == (1, *raw.shape) and back.dtype == torch.float32
    np.testing.assert_array_equal(back_valid[0].numpy(), valid)
    np.testing.assert_array_equal(back[0].numpy(), (raw / 256.0).astype(np.float32))
    with Image.open(path) as image:
        assert image.mode.startswith("I")  # written as 16 bit, as KITTI does


def test_kitti_writer_zeroes_invalid_and_rejects_out_of_range(tmp_path):
    disparity = torch.tensor([[1.0, float("nan"), 3.0]])
    write_kitti_disparity(tmp_path / "a.png", disparity, valid=torch.tensor([[True, True, False]]))
    back, valid = read_kitti_disparity(tmp_path / "a.png")
    assert valid.tolist() == [[[True, False, False]]]
    assert back.tolist() == [[[1.0, 0.0, 0.0]]]
    with pytest.raises(ValueError, match="must lie in"):
        write_kitti_disparity(tmp_path / "b.png", np.array([[300.0]]))
    with pytest.raises(ValueError, match="must lie in"):
        write_kitti_disparity(tmp_path / "c.png", np.array([[0.001]]))  # would read as invalid
    # a mask of another shape with as many elements was reshaped into a scrambled pattern
    for shape in ((4, 3), (12,)):
        with pytest.raises(ValueError, match="does not match the disparity's"):
            write_kitti_disparity(tmp_path / "d.png", np.ones((3, 4)), valid=np.ones(shape, bool))
    write_kitti_disparity(tmp_path / "e.png", np.ones((3, 4)), valid=np.ones((1, 3, 4), bool))


def test_kitti_rejects_8bit_and_truncated(tmp_path):
    Image.fromarray(np.zeros((3, 4), np.uint8)).save(tmp_path / "eight.png")
    with pytest.raises(ValueError, match="16-bit") as info:
        read_kitti_disparity(tmp_path / "eight.png")
    assert "eight.png" in str(info.value)
    write_kitti_disparity(tmp_path / "full.png", np.full((40, 40), 5.0))
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.png"):
        read_kitti_disparity(tmp_path / "cut.png")


def test_read_image_modes(tmp_path):
    rgb = np.array([[[0, 128, 255], [255, 0, 0]]], dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    image = read_image(tmp_path / "rgb.png")
    assert image.shape == (3, 1, 2) and image.dtype == torch.float32
    np.testing.assert_allclose(image[:, 0, 0].numpy(), [0, 128 / 255, 1])
    Image.fromarray(np.array([[0, 255]], np.uint8)).save(tmp_path / "grey.png")
    np.testing.assert_allclose(read_image(tmp_path / "grey.png")[:, 0, 1].numpy(), [1, 1, 1])
    Image.fromarray(np.array([[0, 65535]], np.uint16)).save(tmp_path / "grey16.png")
    np.testing.assert_allclose(read_image(tmp_path / "grey16.png")[:, 0].numpy(), [[0, 1]] * 3)
    rgba = np.concatenate([rgb, np.full((1, 2, 1), 7, np.uint8)], axis=2)
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    assert read_image(tmp_path / "rgba.png").shape == (3, 1, 2)


def test_read_image_keeps_float_values(tmp_path):
    Image.fromarray(np.array([[0.0, 0.5, 1.0]], np.float32)).save(tmp_path / "float.tif")
    image = read_image(tmp_path / "float.tif")
    assert image.shape == (3, 1, 3)
    np.testing.assert_array_equal(image[:, 0].numpy(), [[0, 0.5, 1]] * 3)  # not 0.5 -> 0
    Image.fromarray(np.array([[0.5, 2.0]], np.float32)).save(tmp_path / "bright.tif")
    with pytest.raises(ValueError, match=r"must lie in \[0, 1\], got \[0.5, 2\]") as info:
        read_image(tmp_path / "bright.tif")
    assert str(tmp_path / "bright.tif") in str(info.value)


def _png_header(width: int, height: int) -> bytes:
    """A PNG with only its IHDR (8-bit grey) and IEND chunks."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def test_read_image_decompression_bomb_names_file(tmp_path):
    path = tmp_path / "huge.png"
    path.write_bytes(_png_header(20000, 20000))  # 400 megapixels; Pillow refuses at open
    with pytest.raises(ValueError, match="decompression bomb") as info:
        read_image(path)
    assert str(path) in str(info.value)


def test_read_image_errors(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(ValueError, match="junk.png"):
        read_image(tmp_path / "junk.png")
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "absent.png")


def test_middlebury_calibration(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
        "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
        "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\nisint=0\n"
        "vmin=31\nvmax=257\ndyavg=0.918\ndymax=1.516\n"
    )
    calib = read_middlebury_calibration(path)
    assert calib.cam0[0] == (3997.684, 0.0, 1176.728) and calib.cam1[0][2] == 1307.839
    assert (calib.width, calib.height, calib.ndisp, calib.isint) == (2964, 1988, 280, False)
    assert (calib.doffs, calib.baseline, calib.vmin, calib.vmax) == (131.111, 193.001, 31, 257)
    assert (calib.dyavg, calib.dymax) == (0.918, 1.516)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # a byte-order mark, as some editors add
    assert read_middlebury_calibration(path) == calib


@pytest.mark.parametrize(
    ("replace", "problem"),
    [
        (("ndisp=280", "ndisp=lots"), "ndisp must be a number"),
        (("vmin=31\n", ""), "lacks vmin"),
        (("cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]", "cam0=[1 2; 3 4]"), "3x3"),
        (("isint=0", "isint 0"), "not 'key=value'"),
        (("width=2", "width=inf"), "width must be an integer"),  # was an OverflowError
        (("width=2", "width=2.5"), "width must be an integer"),  # was read as 2
        (("doffs=1", "doffs=nan"), "doffs must be a finite number"),
    ],
)
def test_middlebury_calibration_errors(tmp_path, replace, problem):
    text = (
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\ncam1=[1 0 0; 0 1 0; 0 0 1]\n"
        "doffs=1\nbaseline=1\nwidth=2\nheight=2\nndisp=280\nisint=0\nvmin=31\nvmax=3\n"
        "dyavg=0\ndymax=0\n"
    )
    path = tmp_path / "calib.txt"
    path.write_text(text.replace(*replace))
    with pytest.raises(ValueError, match=problem) as info:
        read_middlebury_calibration(path)
    assert str(path) in str(info.value)


def test_middlebury_calibration_not_utf8_names_file(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_bytes(b"cam0=[1 0 0; 0 1 0; 0 0 1]\ndoffs=\xff\xfe\n")
    with pytest.raises(ValueError, match="not UTF-8") as info:
        read_middlebury_calibration(path)
    assert str(path) in str(info.value)


def _png_16bit_grey(rows: list[list[int]]) -> bytes:
    """A 16-bit greyscale PNG written byte by byte from the PNG specification (no image library),
    as KITTI's devkit writes its disparity maps."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    height, width = len(rows), len(rows[0])
    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)  # depth 16, colour type grey
    scanlines = b"".join(b"\x00" + struct.pack(f">{width}H", *row) for row in rows)  # filter 0
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(scanlines))
            + chunk(b"IEND", b""))


def test_kitti_disparity_known_bytes(tmp_path):
    # value / 256 is the disparity; 0 marks a pixel without ground truth; big-endian samples
    path = tmp_path / "000000_10.png"
    path.write_bytes(_png_16bit_grey([[0, 256, 65535], [1, 12_800, 512]]))
    disparity, valid = read_kitti_disparity(path)
    assert disparity.shape == valid.shape == (1, 2, 3)
    expected = torch.tensor([[[0.0, 1.0, 65535 / 256], [1 / 256, 50.0, 2.0]]])
    torch.testing.assert_close(disparity, expected)
    assert valid.tolist() == [[[False, True, True], [True, True, True]]]
