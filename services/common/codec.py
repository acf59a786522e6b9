"""numpy <-> ``robocritic.v1`` protobuf codecs: tensors, images and observations.

Every decoder treats its input as hostile. It never unpickles anything (there is no pickle anywhere on this
wire), checks every declared size against its limit *before* allocating or decoding, and reports any
problem as one exception type, :class:`CodecError`, whose ``field`` is the path of the offending field, e.g.
``observation.images["corner"].width``. Servers map it to ``INVALID_ARGUMENT`` with ``str(exc)`` as the
details: it never contains a traceback or echoes payload bytes.

Wire conventions (see ``proto/robocritic/v1/tensor.proto``):

* ``Tensor``: ``data`` is ``prod(shape) * itemsize`` bytes, C order, little-endian. ``BOOL`` is one byte per
  element and each byte must be 0 or 1. Floating tensors with NaN/Inf are rejected unless the caller opts in.
* ``Image``: decoded, always ``uint8 [height, width, 3]`` RGB. ``width``/``height`` are mandatory and must
  match the encoded image. Colour handling for PNG/JPEG: RGB is taken as is; conversions that lose nothing
  are done (grayscale ``L``, bilevel ``1`` and palette ``P`` images expand to RGB; an alpha channel is
  dropped only if every pixel is fully opaque); everything else is rejected with a message saying what to
  send: translucent alpha, CMYK, 16-bit or floating-point images.

Decompression bombs: the declared ``width * height`` is checked against ``max_pixels`` first, then the
size in the encoded header (read without decoding pixels) is checked again and must equal the declared one;
only then are pixels decoded. This is the check ``PIL.Image.MAX_IMAGE_PIXELS`` would do, applied per call
without mutating that process-wide global (which would race between threads). PIL still raises its own
``DecompressionBombError`` for headers over twice its global limit (~179 Mpx); that is mapped to
``CodecError`` as well. Decoders are restricted to the declared format (``Image.open(formats=[...])``), so
no other PIL plugin ever parses client bytes.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from PIL import Image as PILImage

from services.common.pb.robocritic.v1 import observation_pb2, tensor_pb2
from services.common.types import Observation

__all__ = [
    "CodecError",
    "CodecLimits",
    "DEFAULT_LIMITS",
    "JPEG",
    "PNG",
    "RAW_RGB8",
    "check_task",
    "image_from_proto",
    "image_to_proto",
    "observation_from_proto",
    "observation_to_proto",
    "tensor_from_proto",
    "tensor_to_proto",
]

PNG = tensor_pb2.IMAGE_ENCODING_PNG
JPEG = tensor_pb2.IMAGE_ENCODING_JPEG
RAW_RGB8 = tensor_pb2.IMAGE_ENCODING_RAW_RGB8

MiB = 1 << 20


class CodecError(ValueError):
    """A payload that cannot be encoded or decoded. ``field`` is the path of the offending field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message

    def __reduce__(self) -> tuple[Any, ...]:  # survive pickling across process boundaries (Ray)
        return (type(self), (self.field, self.message))


@dataclass(frozen=True)
class CodecLimits:
    """What :func:`observation_from_proto` accepts. Servers advertise it via :meth:`to_proto`."""

    max_tensor_bytes: int = 16 * MiB  # one tensor payload (state or one extra)
    max_tensor_dims: int = 8
    max_image_bytes: int = 8 * MiB  # one encoded image payload
    max_image_pixels: int = 3840 * 2160  # one image (4K UHD)
    max_total_pixels: int = 4 * 3840 * 2160  # all images of one observation
    max_images: int = 8
    max_extras: int = 16
    max_task_chars: int = 2000
    max_session_id_chars: int = 128
    max_key_chars: int = 64  # camera and extra names
    require_task: bool = True
    allow_nonfinite: bool = False  # NaN/Inf in state and extras

    def __post_init__(self) -> None:
        for name in (
            "max_tensor_bytes",
            "max_tensor_dims",
            "max_image_bytes",
            "max_image_pixels",
            "max_total_pixels",
            "max_images",
            "max_extras",
            "max_task_chars",
            "max_session_id_chars",
            "max_key_chars",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"CodecLimits.{name} must be a non-negative int, got {value!r}")

    def to_proto(self, max_message_bytes: int = 0) -> observation_pb2.PayloadLimits:
        return observation_pb2.PayloadLimits(
            max_message_bytes=max_message_bytes,
            max_tensor_bytes=self.max_tensor_bytes,
            max_tensor_dims=self.max_tensor_dims,
            max_image_bytes=self.max_image_bytes,
            max_image_pixels=self.max_image_pixels,
            max_total_pixels=self.max_total_pixels,
            max_images=self.max_images,
            max_extras=self.max_extras,
            max_task_chars=self.max_task_chars,
        )


DEFAULT_LIMITS = CodecLimits()

# ---------------------------------------------------------------------------------------------- dtypes

_PB_TO_NP: dict[tensor_pb2.DType, np.dtype] = {
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
    tensor_pb2.DTYPE_FLOAT16: np.dtype("<f2"),
    tensor_pb2.DTYPE_INT8: np.dtype("i1"),
    tensor_pb2.DTYPE_INT16: np.dtype("<i2"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_UINT8: np.dtype("u1"),
    tensor_pb2.DTYPE_UINT16: np.dtype("<u2"),
    tensor_pb2.DTYPE_UINT32: np.dtype("<u4"),
    tensor_pb2.DTYPE_UINT64: np.dtype("<u8"),
    tensor_pb2.DTYPE_BOOL: np.dtype("?"),
}
_NP_TO_PB: dict[str, tensor_pb2.DType] = {
    dt.str: pb for pb, dt in _PB_TO_NP.items()
}  # keyed by '<f4', '|u1', ...
_SUPPORTED = ", ".join(sorted(str(dt.newbyteorder("=")) for dt in _PB_TO_NP.values()))
_FLOAT_DTYPES = (np.dtype("float16"), np.dtype("float32"), np.dtype("float64"))


def _le(dt: np.dtype) -> np.dtype:
    return dt.newbyteorder("<") if dt.byteorder not in ("|", "<") else dt


def _pb_dtype(dt: np.dtype) -> tensor_pb2.DType | None:
    if dt.fields is not None or dt.subdtype is not None:
        return None
    try:
        return _NP_TO_PB.get(_le(dt).str)
    except (TypeError, ValueError):
        return None


def _dtype_name(value: Any) -> str:
    try:
        return str(np.dtype(value).newbyteorder("="))
    except TypeError:
        return repr(value)


def _coerce_expected_dtypes(expect: Any) -> set[str]:
    """Allowed dtypes as little-endian ``dtype.str`` codes ('<f4', '|u1', ...)."""
    items = expect if isinstance(expect, Collection) and not isinstance(expect, str | bytes) else [expect]
    out: set[str] = set()
    for item in items:
        if isinstance(item, int) and not isinstance(item, bool) and item in _PB_TO_NP:
            out.add(_PB_TO_NP[cast(tensor_pb2.DType, item)].str)  # a DType enum value
        else:
            out.add(_le(np.dtype(item)).str)
    return out


def _q(key: str, limit: int = 64) -> str:
    """A map key as it appears in a field path: ``["corner"]`` (JSON-quoted, truncated, ASCII-safe)."""
    shown = key if len(key) <= limit else key[:limit] + "..."
    return "[" + json.dumps(shown, ensure_ascii=True) + "]"


# --------------------------------------------------------------------------------------------- tensors


def tensor_to_proto(
    arr: np.ndarray | np.generic,
    field: str = "tensor",
    *,
    allow_nonfinite: bool = False,
    max_dims: int = DEFAULT_LIMITS.max_tensor_dims,
) -> tensor_pb2.Tensor:
    """Encode a numpy array (or numpy scalar) as a ``Tensor``: little-endian, C order."""
    if isinstance(arr, np.generic):
        arr = np.asarray(arr)
    if not isinstance(arr, np.ndarray):
        raise CodecError(field, f"expected a numpy array, got {type(arr).__name__}")
    pb_dtype = _pb_dtype(arr.dtype)
    if pb_dtype is None:
        raise CodecError(f"{field}.dtype", f"unsupported dtype {arr.dtype!s} (supported: {_SUPPORTED})")
    if arr.ndim > max_dims:
        raise CodecError(f"{field}.shape", f"has {arr.ndim} dimensions, at most {max_dims} allowed")
    if not allow_nonfinite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise CodecError(f"{field}.data", "contains NaN or Inf")
    data = np.ascontiguousarray(arr, dtype=_le(arr.dtype)).tobytes()
    return tensor_pb2.Tensor(dtype=pb_dtype, shape=arr.shape, data=data)


def tensor_from_proto(
    msg: tensor_pb2.Tensor,
    field: str = "tensor",
    *,
    expect_shape: tuple[int | None, ...] | None = None,
    expect_dtype: Any = None,
    max_bytes: int = DEFAULT_LIMITS.max_tensor_bytes,
    max_dims: int = DEFAULT_LIMITS.max_tensor_dims,
    allow_nonfinite: bool = False,
) -> np.ndarray:
    """Decode a ``Tensor`` into a fresh, writable, native-byte-order numpy array.

    ``expect_shape``: exact number of dims, each an int or ``None`` (any size). ``expect_dtype``: a dtype
    (numpy dtype, type, string or ``DType`` enum value) or a collection of allowed ones. All shape, dtype and
    size checks run on the declared metadata before any array is built.
    """
    if not isinstance(msg, tensor_pb2.Tensor):
        raise CodecError(field, f"expected a robocritic.v1.Tensor message, got {type(msg).__name__}")
    dt = _PB_TO_NP.get(msg.dtype)
    if dt is None:
        if msg.dtype == tensor_pb2.DTYPE_UNSPECIFIED:
            raise CodecError(f"{field}.dtype", "is unset (DTYPE_UNSPECIFIED)")
        raise CodecError(f"{field}.dtype", f"unknown dtype enum value {msg.dtype}")
    if expect_dtype is not None:
        allowed = _coerce_expected_dtypes(expect_dtype)
        if dt.str not in allowed:
            wanted = " or ".join(sorted(_dtype_name(a) for a in allowed))
            raise CodecError(f"{field}.dtype", f"expected {wanted}, got {_dtype_name(dt)}")

    shape = tuple(int(d) for d in msg.shape)
    if len(shape) > max_dims:
        raise CodecError(f"{field}.shape", f"has {len(shape)} dimensions, at most {max_dims} allowed")
    for i, d in enumerate(shape):
        if d < 0:
            raise CodecError(f"{field}.shape[{i}]", f"dimension is {d}, must be >= 0")
    if expect_shape is not None:
        if len(shape) != len(expect_shape):
            raise CodecError(
                f"{field}.shape",
                f"expected {len(expect_shape)} dimensions {_fmt_shape(expect_shape)}, got {list(shape)}",
            )
        for i, (got, want) in enumerate(zip(shape, expect_shape, strict=True)):
            if want is not None and got != want:
                raise CodecError(
                    f"{field}.shape[{i}]", f"expected {want} (shape {_fmt_shape(expect_shape)}), got {got}"
                )

    declared = math.prod(shape) * dt.itemsize  # Python ints: no overflow however large the dims
    if declared > max_bytes:
        raise CodecError(
            f"{field}.data",
            f"shape {list(shape)} of {_dtype_name(dt)} is {declared} bytes, over the limit of {max_bytes}",
        )
    data = msg.data
    if len(data) != declared:
        raise CodecError(
            f"{field}.data",
            f"has {len(data)} bytes but shape {list(shape)} of {_dtype_name(dt)} "
            f"({dt.itemsize} bytes each) needs {declared}",
        )
    if dt.kind == "b" and data and int(np.frombuffer(data, dtype=np.uint8).max()) > 1:
        raise CodecError(f"{field}.data", "bool tensor holds bytes other than 0 and 1")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if not allow_nonfinite and dt.kind == "f":
        bad = np.count_nonzero(~np.isfinite(arr))
        if bad:
            raise CodecError(f"{field}.data", f"contains {bad} NaN or Inf value(s)")
    return arr.astype(dt.newbyteorder("="), copy=True)


def _fmt_shape(shape: tuple[int | None, ...]) -> str:
    return "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"


# ---------------------------------------------------------------------------------------------- images

_ENCODING_NAMES = {
    "png": PNG,
    "jpeg": JPEG,
    "jpg": JPEG,
    "raw": RAW_RGB8,
    "raw_rgb8": RAW_RGB8,
}
_PIL_FORMAT = {PNG: "PNG", JPEG: "JPEG"}
_OPAQUE_CONVERTIBLE = {"RGB", "L", "1", "P"}  # convert("RGB") is exact for these (without transparency)
_ALPHA_MODES = {"RGBA", "LA", "PA", "La", "RGBa"}


def _coerce_encoding(encoding: Any, field: str) -> tensor_pb2.ImageEncoding:
    if isinstance(encoding, str):
        value = _ENCODING_NAMES.get(encoding.lower().removeprefix("image_encoding_"))
        if value is None:
            raise CodecError(f"{field}.encoding", f"unknown encoding {encoding!r} (png, jpeg or raw_rgb8)")
        return value
    if encoding in (PNG, JPEG, RAW_RGB8) and not isinstance(encoding, bool):
        return cast(tensor_pb2.ImageEncoding, int(encoding))
    raise CodecError(f"{field}.encoding", f"unknown encoding {encoding!r}")


def image_to_proto(
    arr: np.ndarray,
    encoding: int | str = PNG,
    field: str = "image",
    *,
    jpeg_quality: int = 90,
    png_compress_level: int = 1,
) -> tensor_pb2.Image:
    """Encode a ``uint8 [H, W, 3]`` RGB frame. PNG and RAW_RGB8 are exact; JPEG is lossy.

    ``png_compress_level`` defaults to 1 (fast; camera frames barely compress further at higher levels).
    """
    enc = _coerce_encoding(encoding, field)
    if not isinstance(arr, np.ndarray):
        raise CodecError(field, f"expected a numpy array, got {type(arr).__name__}")
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise CodecError(field, f"expected a uint8 [H, W, 3] RGB array, got {arr.dtype!s} {list(arr.shape)}")
    h, w = int(arr.shape[0]), int(arr.shape[1])
    if h < 1 or w < 1 or h > 2**31 - 1 or w > 2**31 - 1:
        raise CodecError(field, f"image size {w}x{h} is out of range")
    arr = np.ascontiguousarray(arr)
    if enc == RAW_RGB8:
        data = arr.tobytes()
    else:
        buf = io.BytesIO()
        pil = PILImage.fromarray(arr)
        if enc == PNG:
            pil.save(buf, format="PNG", compress_level=png_compress_level)
        else:
            pil.save(buf, format="JPEG", quality=jpeg_quality)
        data = buf.getvalue()
    return tensor_pb2.Image(encoding=enc, width=w, height=h, data=data)


def image_from_proto(
    msg: tensor_pb2.Image,
    field: str = "image",
    *,
    max_pixels: int = DEFAULT_LIMITS.max_image_pixels,
    max_bytes: int = DEFAULT_LIMITS.max_image_bytes,
) -> np.ndarray:
    """Decode an ``Image`` into a fresh ``uint8 [height, width, 3]`` RGB array (see the module docstring)."""
    if not isinstance(msg, tensor_pb2.Image):
        raise CodecError(field, f"expected a robocritic.v1.Image message, got {type(msg).__name__}")
    enc = msg.encoding
    if enc == tensor_pb2.IMAGE_ENCODING_UNSPECIFIED:
        raise CodecError(f"{field}.encoding", "is unset (IMAGE_ENCODING_UNSPECIFIED)")
    if enc not in (PNG, JPEG, RAW_RGB8):
        raise CodecError(f"{field}.encoding", f"unknown encoding enum value {enc}")
    w, h = int(msg.width), int(msg.height)
    if w <= 0:
        raise CodecError(f"{field}.width", f"must be > 0, got {w}")
    if h <= 0:
        raise CodecError(f"{field}.height", f"must be > 0, got {h}")
    if w * h > max_pixels:
        raise CodecError(field, f"declared size {w}x{h} = {w * h} pixels is over the limit of {max_pixels}")
    data = msg.data
    if not data:
        raise CodecError(f"{field}.data", "is empty")
    if len(data) > max_bytes:
        raise CodecError(f"{field}.data", f"is {len(data)} bytes, over the limit of {max_bytes}")

    if enc == RAW_RGB8:
        need = w * h * 3
        if len(data) != need:
            raise CodecError(
                f"{field}.data", f"RAW_RGB8 {w}x{h} needs width*height*3 = {need} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=np.uint8).reshape(h, w, 3).copy()

    fmt = _PIL_FORMAT[enc]
    try:
        pil = PILImage.open(io.BytesIO(data), formats=[fmt])
    except PILImage.DecompressionBombError:
        raise CodecError(f"{field}.data", f"{fmt} header declares an image too large to decode") from None
    except Exception as exc:  # any parser failure on client bytes means "undecodable"
        raise CodecError(f"{field}.data", f"is not a decodable {fmt} image ({type(exc).__name__})") from None
    with pil:
        iw, ih = pil.size
        if iw * ih > max_pixels:
            raise CodecError(
                f"{field}.data",
                f"encoded image is {iw}x{ih} = {iw * ih} pixels, over the limit of {max_pixels}",
            )
        if iw != w:
            raise CodecError(f"{field}.width", f"declared {w} but the encoded image is {iw} pixels wide")
        if ih != h:
            raise CodecError(f"{field}.height", f"declared {h} but the encoded image is {ih} pixels high")
        rawmodes = " ".join(str(t[3]) for t in (pil.tile or []) if len(t) > 3)  # PNG: e.g. "RGB;16B"
        if fmt == "PNG" and ";16" in rawmodes:
            raise CodecError(f"{field}.data", "16-bit-per-channel PNG is not supported (send 8-bit RGB)")
        try:
            pil.load()
            rgb = _to_rgb(pil, field)
            arr = np.array(rgb, dtype=np.uint8)
        except CodecError:
            raise
        except Exception as exc:  # truncated or corrupt pixel data
            raise CodecError(
                f"{field}.data", f"is a truncated or corrupt {fmt} image ({type(exc).__name__})"
            ) from None
    if arr.shape != (h, w, 3):  # defensive: PIL promised RGB of the checked size
        raise CodecError(f"{field}.data", f"decoded to {list(arr.shape)}, expected [{h}, {w}, 3]")
    return arr


def _to_rgb(pil: PILImage.Image, field: str) -> PILImage.Image:
    mode = pil.mode
    has_transparency = "transparency" in pil.info
    if mode == "RGB" and not has_transparency:
        return pil
    if mode in _OPAQUE_CONVERTIBLE and not has_transparency:
        return pil.convert("RGB")
    if mode in _ALPHA_MODES or (mode in _OPAQUE_CONVERTIBLE and has_transparency):
        rgba = pil.convert("RGBA")
        lo, _ = rgba.getchannel("A").getextrema()
        if lo != 255:
            raise CodecError(
                f"{field}.data",
                f"{mode} image has transparent pixels; alpha cannot be dropped losslessly (send RGB)",
            )
        return rgba.convert("RGB")
    raise CodecError(
        f"{field}.data",
        f"unsupported image mode {mode!r}: send 8-bit RGB (grayscale, palette and fully opaque "
        f"alpha are converted; CMYK, 16-bit and floating-point images are not)",
    )


# ---------------------------------------------------------------------------------------- observations


def check_task(task: str, field: str = "task", *, max_chars: int = DEFAULT_LIMITS.max_task_chars) -> str:
    """Reject an empty (or whitespace-only) or over-long task instruction; returns it unchanged."""
    if not task or not task.strip():
        raise CodecError(field, "is empty; a task instruction is required")
    if len(task) > max_chars:
        raise CodecError(field, f"is {len(task)} characters, over the limit of {max_chars}")
    return task


def _check_key(key: str, container: str, max_chars: int) -> None:
    if not key:
        raise CodecError(container, "has an entry with an empty name")
    if len(key) > max_chars:
        raise CodecError(
            f"{container}{_q(key)}", f"name is {len(key)} characters, over the limit of {max_chars}"
        )
    if not key.isprintable():
        raise CodecError(f"{container}{_q(key)}", "name contains non-printable characters")


def observation_to_proto(
    obs: Observation,
    *,
    image_encoding: int | str | Mapping[str, int | str] = PNG,
    jpeg_quality: int = 90,
    field: str = "observation",
) -> observation_pb2.Observation:
    """Encode an :class:`Observation`. ``image_encoding`` may be one encoding or a per-camera mapping."""
    msg = observation_pb2.Observation(
        session_id=obs.session_id, seq=int(obs.seq), timestamp=float(obs.timestamp), task=obs.task
    )
    for name, frame in obs.images.items():
        enc = image_encoding.get(name, PNG) if isinstance(image_encoding, Mapping) else image_encoding
        msg.images[name].CopyFrom(
            image_to_proto(frame, enc, field=f"{field}.images{_q(name)}", jpeg_quality=jpeg_quality)
        )
    msg.state.CopyFrom(tensor_to_proto(np.asarray(obs.state), field=f"{field}.state"))
    for name, value in obs.extras.items():
        msg.extras[name].CopyFrom(tensor_to_proto(np.asarray(value), field=f"{field}.extras{_q(name)}"))
    return msg


def observation_from_proto(
    msg: observation_pb2.Observation,
    limits: CodecLimits = DEFAULT_LIMITS,
    *,
    field: str = "observation",
) -> Observation:
    """Validate and decode an ``Observation`` message.

    ``task`` must be non-empty (``limits.require_task``); ``state`` is required, floating, 1-D ``[S]`` or
    2-D ``[T_obs, S]`` with no empty dimension; images decode to ``uint8 [H, W, 3]``; extras are any
    supported tensors. Map entries are decoded in name order, so the first bad one is reported
    deterministically.
    """
    if not isinstance(msg, observation_pb2.Observation):
        raise CodecError(field, f"expected a robocritic.v1.Observation message, got {type(msg).__name__}")
    if limits.require_task or msg.task:
        check_task(msg.task, f"{field}.task", max_chars=limits.max_task_chars)
    if len(msg.session_id) > limits.max_session_id_chars:
        raise CodecError(
            f"{field}.session_id",
            f"is {len(msg.session_id)} characters, over the limit of {limits.max_session_id_chars}",
        )
    if msg.seq < 0:
        raise CodecError(f"{field}.seq", f"must be >= 0, got {msg.seq}")
    if not math.isfinite(msg.timestamp):
        raise CodecError(f"{field}.timestamp", f"must be finite, got {msg.timestamp}")

    # Images: every cheap check on every entry before decoding any of them.
    if len(msg.images) > limits.max_images:
        raise CodecError(
            f"{field}.images", f"has {len(msg.images)} images, at most {limits.max_images} allowed"
        )
    names = sorted(msg.images)
    total = 0
    for name in names:
        _check_key(name, f"{field}.images", limits.max_key_chars)
        img = msg.images[name]
        total += max(int(img.width), 0) * max(int(img.height), 0)
    if total > limits.max_total_pixels:
        raise CodecError(
            f"{field}.images", f"declare {total} pixels in all, over the limit of {limits.max_total_pixels}"
        )

    # State.
    if not msg.HasField("state"):
        raise CodecError(f"{field}.state", "is missing")
    ndim = len(msg.state.shape)
    if ndim not in (1, 2):
        raise CodecError(
            f"{field}.state.shape",
            f"must be [S] or [T_obs, S], got {ndim} dimensions {list(msg.state.shape)}",
        )
    for i, d in enumerate(msg.state.shape):
        if d < 1:
            raise CodecError(f"{field}.state.shape[{i}]", f"must be >= 1, got {d}")
    state = tensor_from_proto(
        msg.state,
        f"{field}.state",
        expect_dtype=_FLOAT_DTYPES,
        max_bytes=limits.max_tensor_bytes,
        max_dims=limits.max_tensor_dims,
        allow_nonfinite=limits.allow_nonfinite,
    )

    # Extras.
    if len(msg.extras) > limits.max_extras:
        raise CodecError(
            f"{field}.extras", f"has {len(msg.extras)} entries, at most {limits.max_extras} allowed"
        )
    extra_names = sorted(msg.extras)
    for name in extra_names:
        _check_key(name, f"{field}.extras", limits.max_key_chars)

    images = {
        name: image_from_proto(
            msg.images[name],
            f"{field}.images{_q(name)}",
            max_pixels=limits.max_image_pixels,
            max_bytes=limits.max_image_bytes,
        )
        for name in names
    }
    extras = {
        name: tensor_from_proto(
            msg.extras[name],
            f"{field}.extras{_q(name)}",
            max_bytes=limits.max_tensor_bytes,
            max_dims=limits.max_tensor_dims,
            allow_nonfinite=limits.allow_nonfinite,
        )
        for name in extra_names
    }
    return Observation(
        task=msg.task,
        state=state,
        images=images,
        session_id=msg.session_id,
        seq=int(msg.seq),
        timestamp=float(msg.timestamp),
        extras=extras,
    )
