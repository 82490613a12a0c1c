"""ROS bags as RGB-D sources: reader (:class:`BagSource`), topic list (:func:`bag_topics`) and
writer (:func:`write_bag`), through ``rosbags`` (pure Python; no ROS installation).

Formats: ROS 1 ``.bag`` files; ROS 2 bags, as a folder with ``metadata.yaml`` or a bare
``.mcap`` / ``.db3`` file. Messages (``sensor_msgs``):

- ``Image``: colour ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``; depth ``16UC1`` /
  ``mono16`` (millimetres) and ``32FC1`` (metres; NaN = invalid);
- ``CompressedImage``: JPEG or PNG colour; ``compressedDepth`` (``16UC1`` PNG in millimetres or
  ``32FC1`` inverse-depth PNG, the encodings of ``compressed_depth_image_transport``);
- ``CameraInfo``: ``K`` gives fx fy cx cy, ``D`` the distortion (``plumb_bob`` 5 or
  ``rational_polynomial`` 8 coefficients, OpenCV order); the first message is used;
- ``Imu``: angular velocity (rad/s) and linear acceleration (m/s²), in the IMU's frame as
  recorded; a block whose covariance starts with -1 (ROS: "not provided") becomes NaN.

A message's time is its ``header.stamp`` (the bag's record time where the stamp is zero).
Colour and depth are paired one-to-one by nearest stamp within ``max_association_dt_s``
(:func:`cans.imaging.sources.tum.associate`, the rule of TUM's ``associate.py``); a frame's time
is its colour stamp. Depth is assumed registered to the colour image (as in TUM's bags and an
OpenNI driver's ``depth_registered`` topics): a depth image of another size is an error.

A damaged bag (a ROS 1 bag without its index, a truncated ``.mcap`` or ``.db3``, a chunk that
does not decode) is read record by record (a ``.db3`` row by row) up to the damage: the frames before it are yielded and
:attr:`BagSource.damage` says where reading stopped.
"""

from __future__ import annotations

import functools
import logging
import math
import sqlite3
import struct
from collections.abc import Iterable, Iterator
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig
from cans.config.errors import DataError, InputError
from cans.imaging.frames import IMU_COLUMNS, FrameHandle, Intrinsics, RGBDFrame, Source

__all__ = [
    "BAG_QUERY_KEYS",
    "TUM_BAG_TOPICS",
    "BagSource",
    "bag_topics",
    "decode_compressed_depth",
    "encode_compressed_depth",
    "parse_bag_arg",
    "write_bag",
]

log = logging.getLogger(__name__)

#: Keys of ``bag:FILE?key=TOPIC&...``: the colour, depth, CameraInfo and IMU topics.
BAG_QUERY_KEYS = ("rgb", "depth", "info", "imu")

#: The topics of TUM's published RGB-D bags (and what :func:`write_bag` writes by default).
TUM_BAG_TOPICS = {
    "rgb": "/camera/rgb/image_color",
    "depth": "/camera/depth/image",
    "info": "/camera/rgb/camera_info",
    "imu": "/imu",
}

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
IMU = "sensor_msgs/msg/Imu"

_COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
_DEPTH_ENCODINGS = {"16UC1": 1000.0, "mono16": 1000.0, "32FC1": None}
_PNG = b"\x89PNG\r\n\x1a\n"


def parse_bag_arg(arg: str) -> tuple[Path, dict[str, str]]:
    """Split the argument of ``bag:FILE?rgb=T&depth=T&info=T&imu=T`` into path and topics.

    Raises
    ------
    InputError
        An unknown key, a key without a topic, or a key given twice.
    """
    path, sep, query = arg.rpartition("?")
    if not sep or "=" not in query:
        return Path(arg).expanduser(), {}
    topics: dict[str, str] = {}
    for part in query.split("&"):
        key, eq, topic = part.partition("=")
        key = key.strip()
        if key not in BAG_QUERY_KEYS:
            raise InputError(
                f"bag:{arg}: unknown key {key!r}; expected {', '.join(BAG_QUERY_KEYS)} "
                "(bag:FILE?rgb=TOPIC&depth=TOPIC&info=TOPIC&imu=TOPIC)"
            )
        if not eq or not topic.strip():
            raise InputError(f"bag:{arg}: {key}= needs a topic name")
        if key in topics:
            raise InputError(f"bag:{arg}: {key}= given twice")
        topics[key] = topic.strip()
    return Path(path).expanduser(), topics


# --------------------------------------------------------------------------- reading backends


class _Damage(Exception):
    """Reading stopped at damaged data; ``args[0]`` says where and why."""


def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)


class _AnyBackend:
    """A healthy bag through ``rosbags.highlevel.AnyReader`` (every format)."""

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader

        self.ros2 = path.suffix != ".bag"
        self._reader = AnyReader([path], default_typestore=_typestore(self.ros2))
        self._reader.open()
        self.topics = {
            name: (info.msgtype or "?", int(info.msgcount))
            for name, info in self._reader.topics.items()
        }
        self.damage: str | None = None

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes]]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        last = None
        try:
            for conn, t_ns, raw in self._reader.messages(connections=conns):
                last = t_ns
                yield conn.topic, int(t_ns), raw
        except Exception as exc:  # rosbags raises many kinds on damaged data
            where = "" if last is None else f" after the record at {last * 1e-9:.6f} s"
            raise _Damage(f"damaged data{where}: {type(exc).__name__}: {exc}") from exc

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._reader.deserialize(raw, msgtype)

    def close(self) -> None:
        self._reader.close()


class _Scan:
    """A bag read record by record by the subclass's ``_scan()`` (topic, type, time, bytes),
    up to its first damaged record."""

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes]]:
        wanted = set(topics)
        for topic, _msgtype, t_ns, raw in self._scan():
            if topic in wanted:
                yield topic, int(t_ns), raw

    def close(self) -> None:
        pass


class _Ros1Scan(_Scan):
    """A ROS 1 bag read record by record from the start (no index needed), up to the first
    damaged record: what a bag cut short by a crash or a full disk still holds."""

    def __init__(self, path: Path) -> None:
        self.ros2 = False
        self.path = path
        self._ts = _typestore(False)
        self.size = path.stat().st_size
        counts: dict[str, list] = {}
        self.damage = None
        self.good_end = 0
        for topic, msgtype, _t, _raw in self._scan(record_damage=True):
            counts.setdefault(topic, [msgtype, 0])[1] += 1
        self.topics = {k: (v[0], v[1]) for k, v in counts.items()}

    def _scan(self, record_damage: bool = False) -> Iterator[tuple[str, str, int, bytes]]:
        from rosbags.rosbag1.reader import Header, ReaderError, decompressors, read_bytes
        from rosbags.rosbag1.reader import read_uint32 as r_u32
        from rosbags.typesys.msg import normalize_msgtype

        conns: dict[int, tuple[str, str]] = {}
        with self.path.open("rb") as bio:
            if bio.readline() != b"#ROSBAG V2.0\n":
                raise DataError(f"{self.path}: not a ROS 1 bag (no '#ROSBAG V2.0' line)")
            stop = self.good_end if not record_damage else self.size
            while bio.tell() < stop:
                start = bio.tell()
                try:
                    header = Header.read(bio)
                    op = header.get_uint8("op")
                    data = read_bytes(bio, r_u32(bio))
                    records: list[tuple[Header, bytes]] = []
                    if op == 5:  # chunk: decompress and walk its records
                        raw = decompressors[header.get_string("compression")](data)
                        sub = BytesIO(raw)
                        while sub.tell() < len(raw):
                            h = Header.read(sub)
                            records.append((h, read_bytes(sub, r_u32(sub))))
                    elif op in (2, 7):
                        records.append((header, data))
                    out = []
                    for h, d in records:
                        o = h.get_uint8("op")
                        if o == 7:
                            # the data is a field list without the length prefix of a header
                            ch = Header.read(BytesIO(struct.pack("<I", len(d)) + d))
                            conns[h.get_uint32("conn")] = (
                                h.get_string("topic"),
                                normalize_msgtype(ch.get_string("type")),
                            )
                        elif o == 2:
                            cid = h.get_uint32("conn")
                            if cid in conns:
                                out.append((*conns[cid], h.get_time("time"), d))
                except (ReaderError, KeyError, OSError, ValueError, RuntimeError) as exc:
                    if record_damage:
                        self.damage = (
                            f"{self.path}: damaged or truncated at byte {start} of {self.size} "
                            f"({type(exc).__name__}: {exc})"
                        )
                        self.good_end = start
                    return
                if record_damage:
                    self.good_end = bio.tell()
                yield from out

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._ts.deserialize_ros1(raw, msgtype)


class _McapScan(_Scan):
    """An MCAP file read record by record from the start (no summary or footer needed), up
    to the first damaged record."""

    def __init__(self, path: Path) -> None:
        self.ros2 = True
        self.path = path
        self._ts = _typestore(True)
        self.size = path.stat().st_size
        self.damage = None
        self.good_end = 0
        counts: dict[str, list] = {}
        for topic, msgtype, _t, _raw in self._scan(record_damage=True):
            counts.setdefault(topic, [msgtype, 0])[1] += 1
        self.topics = {k: (v[0], v[1]) for k, v in counts.items()}

    @staticmethod
    def _records(buf: BytesIO, end: int) -> Iterator[tuple[int, bytes]]:
        while buf.tell() < end:
            head = buf.read(9)
            if len(head) != 9:
                raise ValueError("record header cut short")
            op, size = head[0], struct.unpack("<Q", head[1:])[0]
            body = buf.read(size)
            if len(body) != size:
                raise ValueError(f"record of {size} bytes cut short at {len(body)}")
            yield op, body

    def _scan(self, record_damage: bool = False) -> Iterator[tuple[str, str, int, bytes]]:
        from rosbags.rosbag2.storage_mcap import decompress

        def string(b: bytes, i: int) -> tuple[str, int]:
            (n,) = struct.unpack_from("<I", b, i)
            return b[i + 4 : i + 4 + n].decode(), i + 4 + n

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        with self.path.open("rb") as bio:
            if bio.read(8) != b"\x89MCAP0\r\n":
                raise DataError(f"{self.path}: not an MCAP file (bad magic)")
            stop = self.good_end if not record_damage else self.size
            while bio.tell() < stop:
                start = bio.tell()
                try:
                    op, body = next(self._records(bio, stop))
                    inner = [(op, body)]
                    if op == 0x06:  # chunk
                        _s, _e, usize, crc = struct.unpack_from("<QQQI", body, 0)
                        comp, i = string(body, 28)
                        (csize,) = struct.unpack_from("<Q", body, i)
                        raw = decompress(body[i + 8 : i + 8 + csize], comp, usize, crc)
                        inner = list(self._records(BytesIO(raw), len(raw)))
                    out = []
                    done = False
                    for o, b in inner:
                        if o == 0x03:
                            (sid,) = struct.unpack_from("<H", b, 0)
                            schemas[sid] = string(b, 2)[0]
                        elif o == 0x04:
                            cid, sid = struct.unpack_from("<HH", b, 0)
                            topic, _ = string(b, 4)
                            channels[cid] = (topic, schemas.get(sid, "?"))
                        elif o == 0x05:
                            cid, _seq, t_ns = struct.unpack_from("<HIQ", b, 0)
                            if cid in channels:
                                out.append((*channels[cid], t_ns, b[22:]))
                        elif o in (0x02, 0x0F):  # footer, data end: the data section is over
                            done = True
                except (StopIteration, ValueError, struct.error, UnicodeDecodeError) as exc:
                    if record_damage:
                        self.damage = (
                            f"{self.path}: damaged or truncated at byte {start} of {self.size} "
                            f"({type(exc).__name__}: {exc})"
                        )
                        self.good_end = start
                    return
                except Exception as exc:  # a chunk that does not decompress (rosbags ReaderError)
                    if record_damage:
                        self.damage = f"{self.path}: damaged chunk at byte {start}: {exc}"
                        self.good_end = start
                    return
                if record_damage:
                    self.good_end = bio.tell()
                yield from out
                if done:
                    if record_damage:
                        self.good_end = bio.tell()
                    return

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._ts.deserialize_cdr(raw, msgtype)


class _Db3Scan(_Scan):
    """A ROS 2 SQLite bag (``.db3``) read row by row in insertion order, up to the first
    damaged page: what a bag cut short by a crash or a full disk still holds.

    SQLite refuses a file shorter than its header says ("database disk image is malformed")
    unless ``writable_schema`` is on, which makes it trust the file's real size; the file is
    opened read-only, so nothing is written.
    """

    def __init__(self, path: Path) -> None:
        self.ros2 = True
        self.path = path
        self._ts = _typestore(True)
        self.damage = None
        self._good_rows: int | None = None
        try:
            con = self._connect()
            try:
                rows = con.execute("SELECT id, name, type FROM topics").fetchall()
            finally:
                con.close()
        except sqlite3.DatabaseError as exc:
            raise DataError(f"{path}: cannot read its topics table ({exc})") from None
        self._topic_of = {int(i): (str(name), str(msgtype)) for i, name, msgtype in rows}
        counts: dict[str, list] = {}
        for topic, msgtype, _t, _raw in self._scan(record_damage=True):
            counts.setdefault(topic, [msgtype, 0])[1] += 1
        self.topics = {k: (v[0], v[1]) for k, v in counts.items()}

    def _connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
        con.execute("PRAGMA writable_schema = ON")
        return con

    def _scan(self, record_damage: bool = False) -> Iterator[tuple[str, str, int, bytes]]:
        con = self._connect()
        n = 0
        last_t: int | None = None
        try:
            cur = con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id")
            while self._good_rows is None or n < self._good_rows:
                try:
                    row = cur.fetchone()
                except sqlite3.DatabaseError as exc:
                    if record_damage:
                        after = (
                            "" if last_t is None else f", after the one at {last_t * 1e-9:.6f} s"
                        )
                        self.damage = (
                            f"{self.path}: damaged or truncated at message {n + 1}{after} ({exc})"
                        )
                    break
                if row is None:
                    break
                n += 1
                last_t = int(row[1])
                if int(row[0]) in self._topic_of:
                    yield (*self._topic_of[int(row[0])], last_t, bytes(row[2]))
        finally:
            con.close()
            if record_damage:
                self._good_rows = n

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self._ts.deserialize_cdr(raw, msgtype)


def _open_backend(path: Path):
    """The healthy reader of the bag at ``path``, or a record-by-record scan when its index,
    summary or footer is damaged; DataError when neither reads it."""
    if not path.exists():
        raise DataError(f"{path}: bag not found")
    try:
        return _AnyBackend(path)
    except Exception as exc:  # rosbags: AnyReaderError, ReaderError, KeyError, ... on damage
        first = f"{type(exc).__name__}: {exc}"
    scan: Path | None = None
    if path.is_file() and path.suffix in (".bag", ".mcap", ".db3"):
        scan = path
    elif path.is_dir():
        files = sorted(path.glob("*.mcap")) or sorted(path.glob("*.db3"))
        scan = files[0] if len(files) == 1 else None
    if scan is not None:
        scanners = {".bag": _Ros1Scan, ".mcap": _McapScan, ".db3": _Db3Scan}
        try:
            backend = scanners[scan.suffix](scan)
        except DataError:
            raise
        except OSError as exc:
            raise DataError(f"{path}: cannot read the bag: {exc}") from exc
        if backend.topics:
            log.warning("%s: %s; read record by record instead", path, first)
            return backend
    raise DataError(f"{path}: cannot read as a ROS bag ({first})")


# --------------------------------------------------------------------------- messages


def _header_stamp_ns(raw: bytes, ros2: bool) -> int:
    """``header.stamp`` of a serialised message that starts with a ``std_msgs/Header``,
    read without deserialising the rest (the images)."""
    if ros2:  # CDR: 4-byte encapsulation (byte 1: 1 = little endian), then sec int32, nanosec
        fmt = "<iI" if raw[1] == 1 else ">iI"
    else:  # ROS 1: seq uint32, then secs uint32, nsecs uint32
        fmt = "<II"
    sec, nsec = struct.unpack_from(fmt, raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def _fields(msg: Any, *names: str) -> Any:
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


def _image_array(msg: Any, topic: str) -> tuple[str, np.ndarray]:
    """A ``sensor_msgs/Image`` as ("rgb", uint8 H×W×3) or ("depth", float32 H×W metres)."""
    enc = str(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or data.size < h * step:
        raise DataError(
            f"{topic}: Image of {w}x{h} with step {step} holds {data.size} bytes, "
            f"expected {h * step}"
        )
    rows = data[: h * step].reshape(h, step)
    if enc in _COLOUR_ENCODINGS:
        ch = {"mono8": 1, "rgb8": 3, "bgr8": 3}.get(enc, 4)
        img = rows[:, : w * ch].reshape(h, w, ch)
        if enc == "mono8":
            return "rgb", np.repeat(img, 3, axis=2)
        if enc.startswith("bgr"):
            return "rgb", np.ascontiguousarray(img[:, :, 2::-1])
        return "rgb", np.ascontiguousarray(img[:, :, :3])
    if enc in _DEPTH_ENCODINGS:
        big = bool(msg.is_bigendian)
        if enc == "32FC1":
            d = rows[:, : w * 4].copy().view(">f4" if big else "<f4").reshape(h, w)
            return "depth", d.astype(np.float32)
        d = rows[:, : w * 2].copy().view(">u2" if big else "<u2").reshape(h, w)
        return "depth", np.divide(d, np.float32(1000.0), dtype=np.float32)
    raise DataError(
        f"{topic}: image encoding {enc!r} is not supported; expected "
        f"{', '.join(_COLOUR_ENCODINGS)} (colour) or 16UC1, mono16 (mm), 32FC1 (m) (depth)"
    )


def decode_compressed_depth(fmt: str, data: bytes, topic: str = "depth") -> np.ndarray:
    """Decode a ``compressedDepth`` ``CompressedImage`` to float32 metres (0 = invalid).

    Parameters
    ----------
    fmt : str
        The message's ``format``, e.g. ``"16UC1; compressedDepth png"`` or
        ``"32FC1; compressedDepth"``.
    data : bytes
        A 12-byte configuration header (format int32, quantisation a, b float32) and a PNG.

    Returns
    -------
    numpy.ndarray
        float32 (H, W) metres: ``16UC1`` = millimetres / 1000; ``32FC1`` = a / (v - b) for
        the 16-bit PNG value v != 0 (``compressed_depth_image_transport``'s inverse depth).
    """
    import cv2

    enc = fmt.split(";")[0].strip()
    if enc not in ("16UC1", "32FC1") or "rvl" in fmt.lower():
        raise DataError(
            f"{topic}: compressedDepth format {fmt!r} is not supported; expected "
            "'16UC1; compressedDepth [png]' or '32FC1; compressedDepth [png]'"
        )
    buf = bytes(data)
    at = buf.find(_PNG, 0, 64)
    if at < 0:
        raise DataError(f"{topic}: compressedDepth data holds no PNG image")
    img = cv2.imdecode(np.frombuffer(buf[at:], np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise DataError(f"{topic}: compressedDepth PNG does not decode to one 16-bit channel")
    if enc == "16UC1":
        return np.divide(img, np.float32(1000.0), dtype=np.float32)
    if at < 12:
        raise DataError(f"{topic}: 32FC1 compressedDepth without its quantisation header")
    qa, qb = struct.unpack_from("<ff", buf, at - 8)
    return _inverse_depth_table(qa, qb)[img]


@functools.lru_cache(maxsize=8)
def _inverse_depth_table(qa: float, qb: float) -> np.ndarray:
    """float32 depth of every 16-bit inverse-depth value (0 → 0 = invalid): one gather per
    image instead of a division per pixel (3 ms → under 1 ms at 640×480)."""
    v = np.arange(65536, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.float32(qa) / (v - np.float32(qb))
    d[0] = 0.0
    d[~np.isfinite(d) | (d < 0)] = 0.0
    d.flags.writeable = False
    return d


def encode_compressed_depth(
    depth_m: np.ndarray, encoding: str = "16UC1", depth_max_m: float = 10.0, quant: float = 100.0
) -> tuple[str, bytes]:
    """Encode float32 metres as a ``compressedDepth`` message body (``format``, ``data``).

    ``16UC1``: millimetres rounded, as a 16-bit PNG (0 = invalid; beyond 65.535 m → 0);
    ``32FC1``: ``compressed_depth_image_transport``'s inverse depth, ``v = a / d + b`` with
    ``a = q (q + 1)``, ``b = 1 - a / depth_max_m``.
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if encoding == "16UC1":
        mm = np.where(valid, np.rint(d.astype(np.float64) * 1000.0), 0)
        mm[(mm > 65535) | (mm < 0)] = 0
        img, qa, qb = mm.astype(np.uint16), 0.0, 0.0
    elif encoding == "32FC1":
        qa = float(quant * (quant + 1.0))
        qb = float(1.0 - qa / depth_max_m)
        with np.errstate(divide="ignore"):
            inv = np.where(valid & (d <= depth_max_m), qa / np.where(valid, d, 1) + qb, 0)
        img = np.clip(np.rint(inv), 0, 65535).astype(np.uint16)
    else:
        raise InputError(f"encoding: expected '16UC1' or '32FC1', got {encoding!r}")
    ok, png = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV always encodes uint16 PNG
        raise DataError("cannot encode the depth PNG")
    return f"{encoding}; compressedDepth png", struct.pack("<iff", 0, qa, qb) + png.tobytes()


def _decode_image(msgtype: str, msg: Any, topic: str) -> tuple[str, np.ndarray]:
    if msgtype == IMAGE:
        return _image_array(msg, topic)
    import cv2

    fmt = str(msg.format)
    if "compresseddepth" in fmt.lower():
        return "depth", decode_compressed_depth(fmt, msg.data, topic)
    img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(
            f"{topic}: CompressedImage (format {fmt!r}) does not decode; expected JPEG or PNG"
        )
    return "rgb", cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _role(msgtype: str, msg: Any) -> str | None:
    """ "rgb", "depth" or None (an encoding this reader does not know) of an image message."""
    if msgtype == COMPRESSED:
        return "depth" if "compresseddepth" in str(msg.format).lower() else "rgb"
    enc = str(msg.encoding)
    if enc in _COLOUR_ENCODINGS:
        return "rgb"
    if enc in _DEPTH_ENCODINGS:
        return "depth"
    return None


def _intrinsics(msg: Any, topic: str, depth_scale: float) -> Intrinsics:
    K = np.asarray(_fields(msg, "k", "K"), dtype=np.float64).ravel()
    D = np.asarray(_fields(msg, "d", "D"), dtype=np.float64).ravel()
    w, h = int(msg.width), int(msg.height)
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise DataError(
            f"{topic}: CameraInfo K is {K.tolist()}; expected fx = K[0] > 0 and fy = K[4] > 0 "
            "(an uncalibrated camera publishes zeros: calibrate it, or put a camera.json "
            "beside the bag)"
        )
    if w <= 0 or h <= 0:
        raise DataError(
            f"{topic}: CameraInfo size is {w}x{h}; expected a positive width and height"
        )
    dist: tuple[float, ...] = ()
    if D.size and np.any(D != 0):
        if D.size not in (4, 5, 8):
            model = getattr(msg, "distortion_model", "?")
            raise DataError(
                f"{topic}: CameraInfo D has {D.size} coefficients (model {model!r}); expected "
                "4, 5 (plumb_bob) or 8 (rational_polynomial)"
            )
        dist = tuple(float(x) for x in D)
    return Intrinsics(float(K[0]), float(K[4]), float(K[2]), float(K[5]), w, h, depth_scale, dist)


def _imu_row(msg: Any, stamp_s: float) -> list[float]:
    def block(vec: Any, cov: Any) -> list[float]:
        c = np.asarray(cov, dtype=np.float64).ravel()
        if c.size and c[0] == -1:  # ROS: covariance[0] = -1 means "not provided"
            return [math.nan] * 3
        return [float(vec.x), float(vec.y), float(vec.z)]

    return [
        stamp_s,
        *block(msg.angular_velocity, msg.angular_velocity_covariance),
        *block(msg.linear_acceleration, msg.linear_acceleration_covariance),
    ]


def bag_topics(path: str | Path) -> list[dict[str, Any]]:
    """The topics of a bag: ``[{"topic", "type", "count"}]`` sorted by topic name.

    ``type`` is the ROS 2 style name (``sensor_msgs/msg/Image``); ``count`` the number of
    messages (in a damaged bag, those before the damage).

    Raises
    ------
    DataError
        The path is missing or is not a readable bag.
    """
    backend = _open_backend(Path(path).expanduser())
    try:
        return [
            {"topic": t, "type": mt, "count": n} for t, (mt, n) in sorted(backend.topics.items())
        ]
    finally:
        backend.close()


# --------------------------------------------------------------------------- the source


class BagSource(Source):
    """Frames of a ROS 1 or ROS 2 bag (see the module docstring).

    Parameters
    ----------
    arg : str or Path
        ``FILE`` or ``FILE?rgb=TOPIC&depth=TOPIC&info=TOPIC&imu=TOPIC`` (any subset of the keys;
        a topic not named is found automatically when exactly one topic fits).
    config : CansConfig, optional
        ``imaging.sources``: ``max_association_dt_s``, ``skip_bad``, ``undistort``.

    Attributes
    ----------
    path : Path
        The bag file or folder.
    topics : dict
        The topics read, by role (``rgb``, ``depth``, ``info`` and ``imu`` when present).
    intrinsics, raw_intrinsics : Intrinsics
        Of the frames yielded (undistorted) / as the CameraInfo gives them.
    damage : str or None
        Where and why reading stopped early (a truncated or corrupt bag), else None.
    registered : bool
        True: the depth topic is taken to be registered to the colour camera.

    Raises
    ------
    InputError
        A named topic missing or of the wrong type; two candidate topics and no choice.
    DataError
        Not a bag; no colour or depth topic; an encoding this reader does not know; a missing
        or all-zero CameraInfo.
    """

    registered = True

    def __init__(self, arg: str | Path, config: CansConfig | None = None) -> None:
        cfg = (config if config is not None else CansConfig()).imaging.sources
        self.path, named = parse_bag_arg(str(arg))
        self.skip_bad = bool(cfg.skip_bad)
        self.skipped = 0
        self._b = _open_backend(self.path)
        try:
            self._setup(named, cfg)
        except BaseException:
            self._b.close()
            raise

    # -- opening -----------------------------------------------------------------------------

    def _peek(self, topic: str) -> Any:
        msgtype = self._b.topics[topic][0]
        try:
            for _t, _ns, raw in self._b.messages([topic]):
                return self._b.deserialize(raw, msgtype)
        except _Damage:
            return None
        return None

    def _pick(self, role: str, named: dict[str, str], kinds: tuple[str, ...]) -> str | None:
        topics = self._b.topics
        listing = ", ".join(f"{t} ({mt})" for t, (mt, _n) in sorted(topics.items())) or "none"
        if role in named:
            t = named[role]
            if t not in topics:
                raise InputError(f"{self.path}: {role}={t}: no such topic; topics: {listing}")
            if topics[t][0] not in kinds:
                raise InputError(
                    f"{self.path}: {role}={t} is a {topics[t][0]}; expected {' or '.join(kinds)}"
                )
            return t
        cands = [t for t, (mt, n) in sorted(topics.items()) if mt in kinds and n > 0]
        if role in ("rgb", "depth"):
            unknown = []
            fit = []
            for t in cands:
                msg = self._peek(t)
                r = _role(topics[t][0], msg) if msg is not None else None
                if r == role:
                    fit.append(t)
                elif r is None and msg is not None:
                    unknown.append(f"{t} ({getattr(msg, 'encoding', '?')!r})")
            cands = fit
            if not cands and unknown:
                raise DataError(
                    f"{self.path}: no {role} image topic of a known encoding; "
                    f"{', '.join(unknown)}: expected {', '.join(_COLOUR_ENCODINGS)} (colour) or "
                    "16UC1, mono16, 32FC1 (depth)"
                )
        if role == "info" and len(cands) > 1:
            # the CameraInfo beside the colour topic describes the images (depth is registered)
            ns = named.get("rgb") or self.topics.get("rgb", "")
            ns = ns.rsplit("/", 1)[0] if ns else ""
            near = [t for t in cands if ns and t.rsplit("/", 1)[0] == ns]
            cands = near if len(near) == 1 else cands
        if len(cands) > 1:
            raise InputError(
                f"{self.path}: {len(cands)} candidate {role} topics ({', '.join(cands)}); "
                f"choose one with bag:FILE?{role}=TOPIC"
            )
        return cands[0] if cands else None

    def _setup(self, named: dict[str, str], cfg: Any) -> None:
        self.damage = self._b.damage
        self.topics: dict[str, str] = {}
        images = (IMAGE, COMPRESSED)
        for role, kinds in (("rgb", images), ("depth", images), ("info", (INFO,)), ("imu", (IMU,))):
            t = self._pick(role, named, kinds)
            if t is None and role in ("rgb", "depth"):
                what = "colour (Image rgb8/bgr8/mono8 or CompressedImage JPEG/PNG)"
                if role == "depth":
                    what = "depth (Image 16UC1/32FC1 or CompressedImage compressedDepth)"
                listing = ", ".join(f"{k} ({v[0]})" for k, v in sorted(self._b.topics.items()))
                raise DataError(f"{self.path}: no {what} topic; topics: {listing or 'none'}")
            if t is not None:
                self.topics[role] = t
        self._rgb_type = self._b.topics[self.topics["rgb"]][0]
        self._depth_type = self._b.topics[self.topics["depth"]][0]
        # one pass over the bag: header stamps of the images (not decoded), IMU, first CameraInfo
        t_rgb: list[int] = []
        t_depth: list[int] = []
        imu_rows: list[list[float]] = []
        info_msg = None
        ros2 = self._b.ros2
        wanted = [self.topics[r] for r in ("rgb", "depth", "info", "imu") if r in self.topics]
        try:
            for topic, t_ns, raw in self._b.messages(wanted):
                if topic == self.topics["rgb"] or topic == self.topics["depth"]:
                    stamp = _header_stamp_ns(raw, ros2) or t_ns
                    if topic == self.topics["rgb"]:
                        t_rgb.append(stamp)
                    if topic == self.topics["depth"]:
                        t_depth.append(stamp)
                elif topic == self.topics.get("info"):
                    if info_msg is None:
                        info_msg = self._b.deserialize(raw, INFO)
                elif topic == self.topics.get("imu"):
                    m = self._b.deserialize(raw, IMU)
                    stamp = _header_stamp_ns(raw, ros2) or t_ns
                    imu_rows.append(_imu_row(m, stamp * 1e-9))
        except _Damage as exc:
            self.damage = f"{self.path}: {exc}"
        # the scale a TUM export of these frames uses for its 16-bit depth (mm for 16UC1 depth)
        first_depth = self._peek(self.topics["depth"])
        enc = getattr(first_depth, "encoding", getattr(first_depth, "format", ""))
        depth_scale = 1000.0 if str(enc).startswith(("16UC1", "mono16")) else 5000.0
        cam = self.path.parent / "camera.json" if self.path.is_file() else self.path / "camera.json"
        if cam.is_file():
            from cans.imaging.sources.intrinsics import intrinsics_from_json

            self.raw_intrinsics = intrinsics_from_json(cam, default_scale=depth_scale)
        elif "info" not in self.topics or info_msg is None:
            raise DataError(
                f"{self.path}: no sensor_msgs/CameraInfo message for {self.topics['rgb']}; "
                "expected one (name it with ?info=TOPIC) or a camera.json beside the bag"
            )
        else:
            self.raw_intrinsics = _intrinsics(info_msg, self.topics["info"], depth_scale)
        self._maps = None
        r = self.raw_intrinsics
        if cfg.undistort and r.distortion:
            from cans.imaging.sources.tum import _undistort_maps

            self._maps = _undistort_maps(r)
            self.intrinsics = Intrinsics(r.fx, r.fy, r.cx, r.cy, r.width, r.height, r.depth_scale)
        else:
            self.intrinsics = r
        from cans.imaging.sources.tum import associate

        a = np.array(t_rgb, dtype=np.int64)
        b = np.array(t_depth, dtype=np.int64)
        # pair on seconds relative to the first stamp: float64 keeps nanoseconds there
        t0 = int(min(a.min() if a.size else 0, b.min() if b.size else 0))
        pairs = associate((a - t0) * 1e-9, (b - t0) * 1e-9, cfg.max_association_dt_s)
        self._pairs = pairs
        self._stamps = np.array([a[i] * 1e-9 for i, _ in pairs], dtype=np.float64)
        imu = np.array(imu_rows, dtype=np.float64).reshape(-1, len(IMU_COLUMNS))
        self._imu = imu[np.argsort(imu[:, 0], kind="stable")]
        if self.damage:
            log.warning("%s (%d frames before it)", self.damage, len(pairs))

    # -- reading -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._pairs)

    @property
    def stamps(self) -> np.ndarray:
        """Frame times (s, the colour stamps), in order."""
        return self._stamps.copy()

    def _decode(self, n: int, raw_rgb: bytes, raw_depth: bytes, index: int, prev: float):
        import cv2

        intr = self.raw_intrinsics
        rt, dt = self.topics["rgb"], self.topics["depth"]
        try:
            role_c, rgb = _decode_image(
                self._rgb_type, self._b.deserialize(raw_rgb, self._rgb_type), rt
            )
            role_d, depth = _decode_image(
                self._depth_type, self._b.deserialize(raw_depth, self._depth_type), dt
            )
        except DataError:
            raise
        except Exception as exc:  # a message that does not deserialise
            raise DataError(f"{self.path}: frame {n}: cannot decode: {exc}") from exc
        if role_c != "rgb":
            raise DataError(f"{rt}: frame {n} is a depth image; expected colour")
        if role_d != "depth":
            raise DataError(f"{dt}: frame {n} is a colour image; expected depth")
        want = (intr.height, intr.width)
        for topic, img in ((rt, rgb), (dt, depth)):
            if img.shape[:2] != want:
                raise DataError(
                    f"{topic}: frame {n} is {img.shape[1]}x{img.shape[0]}, expected "
                    f"{want[1]}x{want[0]} (the CameraInfo size; depth must be registered to colour)"
                )
        # NaN (32FC1's invalid) survives the nearest-neighbour remap; RGBDFrame sets it to 0
        if self._maps is not None:
            mx, my = self._maps
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        stamp = float(self._stamps[n])
        t = self._imu[:, 0]
        return RGBDFrame(
            index=index,
            stamp_s=stamp,
            rgb=rgb,
            depth_m=depth,
            intrinsics=self.intrinsics,
            imu=self._imu[(t > prev) & (t <= stamp)],
        )

    def _raw_pairs(self) -> Iterator[tuple[int, bytes, bytes]]:
        """(pair number, colour bytes, depth bytes) in frame order, one pass over the bag."""
        rt, dt = self.topics["rgb"], self.topics["depth"]
        of_rgb = {i: k for k, (i, _j) in enumerate(self._pairs)}
        of_depth = {j: k for k, (_i, j) in enumerate(self._pairs)}
        pending: dict[int, list] = {}
        seen = {rt: 0, dt: 0}
        nxt = 0
        try:
            for topic, _t, raw in self._b.messages([rt, dt]):
                if nxt >= len(self._pairs):
                    return
                ordinal = seen[topic]
                seen[topic] += 1
                # a topic may be both (not useful, but legal): colour first
                k = (of_rgb if topic == rt else of_depth).get(ordinal)
                if k is None:
                    continue
                slot = pending.setdefault(k, [None, None])
                slot[0 if topic == rt else 1] = raw
                while nxt in pending and None not in pending[nxt]:
                    c, d = pending.pop(nxt)
                    yield nxt, c, d
                    nxt += 1
        except _Damage as exc:  # found at open already; never past the frames counted there
            log.warning("%s: %s", self.path, exc)

    def handles(self) -> Iterator[FrameHandle]:
        """A :class:`~cans.imaging.frames.FrameHandle` per colour/depth pair; the images are
        read from the bag as the handle is yielded and decoded only by ``load()``."""
        prev = -math.inf
        t = self._imu[:, 0]
        for n, c, d in self._raw_pairs():
            stamp = float(self._stamps[n])
            imu = self._imu[(t > prev) & (t <= stamp)]
            yield FrameHandle(n, stamp, imu, functools.partial(self._decode, n, c, d, n, prev))
            prev = stamp

    def __iter__(self) -> Iterator[RGBDFrame]:
        prev = -math.inf
        index = 0
        for n, c, d in self._raw_pairs():
            try:
                frame = self._decode(n, c, d, index, prev)
            except DataError:
                if not self.skip_bad:
                    raise
                self.skipped += 1
                continue
            prev = frame.stamp_s
            index += 1
            yield frame

    def close(self) -> None:
        b, self._b = getattr(self, "_b", None), None
        if b is not None:
            b.close()


# --------------------------------------------------------------------------- writing


def write_bag(
    source_or_frames: Source | Iterable[RGBDFrame],
    out: str | Path,
    *,
    storage: str = "mcap",
    compression: str | None = None,
    depth_encoding: str = "32FC1",
    topics: dict[str, str] | None = None,
) -> int:
    """Write frames as a ROS bag that :class:`BagSource` reads back.

    Per frame: the colour image (``Image`` rgb8, or ``CompressedImage`` PNG/JPEG on
    ``<rgb>/compressed``), the depth image (``Image`` 32FC1 metres or 16UC1 millimetres, or a
    ``compressedDepth`` PNG on ``<depth>/compressedDepth``) and a ``CameraInfo``, all stamped
    with the frame time; one ``Imu`` per IMU row (a NaN block written as covariance[0] = -1).
    Ground truth is not written.

    Parameters
    ----------
    source_or_frames : Source or iterable of RGBDFrame
        What to write; all frames must share one intrinsics.
    out : str or Path
        ``*.bag``: a ROS 1 bag; anything else: a ROS 2 bag folder (``storage`` ``mcap`` or
        ``sqlite3``). Must not exist.
    compression : {None, "png", "jpeg"}
        Colour as raw ``Image`` (None) or ``CompressedImage``; with either, depth becomes
        ``compressedDepth``.
    depth_encoding : {"32FC1", "16UC1"}
        Of the depth images (raw or compressed).
    topics : dict, optional
        Topic names by role (``rgb depth info imu``); TUM's by default (:data:`TUM_BAG_TOPICS`).

    Returns
    -------
    int
        Frames written.

    Raises
    ------
    InputError
        An unknown option, differing intrinsics, decreasing timestamps, no frames.
    DataError
        The output exists or cannot be written.
    """
    import cv2

    out = Path(out)
    names = {**TUM_BAG_TOPICS, **(topics or {})}
    if compression not in (None, "png", "jpeg"):
        raise InputError(f"compression: expected None, 'png' or 'jpeg', got {compression!r}")
    if depth_encoding not in ("32FC1", "16UC1"):
        raise InputError(f"depth_encoding: expected '32FC1' or '16UC1', got {depth_encoding!r}")
    if storage not in ("mcap", "sqlite3"):
        raise InputError(f"storage: expected 'mcap' or 'sqlite3', got {storage!r}")
    if out.exists():
        raise DataError(f"{out}: exists already; a bag is never overwritten")
    ros1 = out.suffix == ".bag"
    ts = _typestore(not ros1)
    T = ts.types
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(out)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(out, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    rgb_topic = names["rgb"] + ("/compressed" if compression else "")
    depth_topic = names["depth"] + ("/compressedDepth" if compression else "")
    n = 0
    last = -math.inf
    intr: Intrinsics | None = None
    seq = 0

    def header(stamp_ns: int, frame_id: str):
        t = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if ros1:
            return T["std_msgs/msg/Header"](seq=seq, stamp=t, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)

    try:
        writer.open()
    except Exception as exc:
        raise DataError(f"{out}: cannot create the bag: {exc}") from exc
    try:
        kinds = COMPRESSED if compression else IMAGE
        c_rgb = writer.add_connection(rgb_topic, kinds, typestore=ts)
        c_depth = writer.add_connection(depth_topic, kinds, typestore=ts)
        c_info = writer.add_connection(names["info"], INFO, typestore=ts)
        c_imu = writer.add_connection(names["imu"], IMU, typestore=ts)
        for frame in source_or_frames:
            if not isinstance(frame, RGBDFrame):
                raise InputError(f"expected RGBDFrame objects, got {type(frame).__name__}")
            if intr is None:
                intr = frame.intrinsics
            elif frame.intrinsics != intr:
                raise InputError(f"frame {frame.index}: intrinsics differ from the first frame's")
            if frame.stamp_s <= last:
                raise InputError(
                    f"frame {frame.index}: timestamp {frame.stamp_s} does not increase "
                    f"(previous {last})"
                )
            last = frame.stamp_s
            ns = round(frame.stamp_s * 1e9)
            h, w = frame.depth_m.shape
            hdr = header(ns, "camera_rgb_optical_frame")
            if compression:
                ext = ".png" if compression == "png" else ".jpg"
                ok, enc = cv2.imencode(ext, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
                msg = T[COMPRESSED](header=hdr, format=compression, data=enc.ravel())
                fmt, data = encode_compressed_depth(frame.depth_m, depth_encoding)
                dmsg = T[COMPRESSED](
                    header=hdr, format=fmt, data=np.frombuffer(data, dtype=np.uint8)
                )
            else:
                msg = T[IMAGE](
                    header=hdr, height=h, width=w, encoding="rgb8", is_bigendian=0,
                    step=w * 3, data=np.ascontiguousarray(frame.rgb).ravel(),
                )  # fmt: skip
                if depth_encoding == "32FC1":
                    raw = np.ascontiguousarray(frame.depth_m, dtype="<f4").view(np.uint8)
                    step = w * 4
                else:
                    mm = np.rint(frame.depth_m.astype(np.float64) * 1000.0)
                    mm[(mm > 65535) | (mm < 0)] = 0
                    raw = mm.astype("<u2").view(np.uint8)
                    step = w * 2
                dmsg = T[IMAGE](
                    header=hdr, height=h, width=w, encoding=depth_encoding, is_bigendian=0,
                    step=step, data=raw.ravel(),
                )  # fmt: skip
            K = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], dtype=np.float64)
            P = np.array(
                [intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64
            )
            D = np.asarray(intr.distortion, dtype=np.float64)
            model = "rational_polynomial" if D.size == 8 else "plumb_bob"
            roi = T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            )
            geo = {"d": D, "k": K, "r": np.eye(3).ravel(), "p": P}
            if ros1:
                geo = {k.upper(): v for k, v in geo.items()}
            info = T[INFO](
                header=hdr, height=h, width=w, distortion_model=model, binning_x=0,
                binning_y=0, roi=roi, **geo,
            )  # fmt: skip
            writer.write(c_rgb, ns, serialize(msg, kinds))
            writer.write(c_depth, ns, serialize(dmsg, kinds))
            writer.write(c_info, ns, serialize(info, INFO))
            for row in frame.imu:
                rns = round(float(row[0]) * 1e9)
                imsg = _imu_msg(T, header(rns, "imu"), row)
                writer.write(c_imu, rns, serialize(imsg, IMU))
            seq += 1
            n += 1
        if intr is None:
            raise InputError("write_bag: no frames to write")
    except BaseException:
        try:
            writer.close()
        finally:
            _remove(out)
        raise
    writer.close()
    return n


def _imu_msg(T: Any, hdr: Any, row: np.ndarray) -> Any:
    V3 = T["geometry_msgs/msg/Vector3"]
    gyro, acc = row[1:4], row[4:7]

    def cov(v: np.ndarray) -> np.ndarray:
        c = np.zeros(9)
        if not np.all(np.isfinite(v)):
            c[0] = -1.0
        return c

    def vec(v: np.ndarray) -> Any:
        v = np.where(np.isfinite(v), v, 0.0)
        return V3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    ocov = np.zeros(9)
    ocov[0] = -1.0  # no orientation estimate
    return T[IMU](
        header=hdr, orientation=q, orientation_covariance=ocov,
        angular_velocity=vec(gyro), angular_velocity_covariance=cov(gyro),
        linear_acceleration=vec(acc), linear_acceleration_covariance=cov(acc),
    )  # fmt: skip


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists():
        path.unlink()
