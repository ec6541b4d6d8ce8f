"""Output files: textured GLB, OBJ + MTL + texture, texture images, JSON report, views grid.

Every writer is atomic: it writes a temporary file in the destination folder (a hidden name
ending in the real extension, so format-by-extension libraries pick the right encoder), fsyncs it
and renames it over the destination with :func:`os.replace`. On any exception, KeyboardInterrupt
included, the temporary files are removed and the destination is left as it was; a destination
that cannot be written (missing folder, no permission, disk full) raises
:class:`~texfusion_rt.errors.OutputError` naming the path.

Several writes become one with :func:`transaction`: inside it, writers leave their files under
the temporary names, and only when the block ends without an error are all of them renamed, in
the order written, with SIGINT/SIGTERM/SIGHUP held back meanwhile. :func:`output_lock` keeps two
processes from writing the same outputs at once (an advisory ``fcntl.flock`` on ``STEM.lock``).

Conventions (see :mod:`texfusion_rt.gbuffer`): UV ``u`` right, ``v`` up, origin at the
bottom-left of the texture image; images and textures are ``(H, W, C)`` arrays with row 0 at the
top, either uint8 / uint16 (full range) or float in [0, 1] (values outside are clipped when
written to an integer format). Colour values are display-referred sRGB, as the decoded views
are: PNG stores them as they are (so does the GLB's embedded PNG, glTF's ``baseColorTexture`` being
sRGB by the spec), while EXR, a scene-linear format, stores them linear (the sRGB curve decoded,
:func:`~texfusion_rt.consistency.srgb_to_linear`; alpha, a fourth or second channel, as given).

trimesh, Pillow and OpenImageIO are imported inside the functions that need them: they are heavy,
and ``import texfusion_rt`` (or a math module) must not load them.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import logging
import math
import os
import tempfile
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from .consistency import srgb_to_linear
from .errors import OutputError
from .geometry import smooth_normals
from .interrupts import signals_held

log = logging.getLogger(__name__)

TEXTURE_FORMATS = (".png", ".exr")


# ---------------------------------------------------------------------------------------------
# atomic writes


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (no window in which
    another thread would create files with umask 0)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_destination(path: str | os.PathLike) -> None:
    """Raise OutputError unless ``path`` could be written: its folder exists and is writable and
    it is not itself a folder. For failing fast before long work; writers check again."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it is a folder")
    parent = path.parent
    if not parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: folder {parent} is not writable")


def refuse_inputs(destinations, inputs) -> None:
    """Raise :class:`OutputError` when a destination is one of the ``inputs`` files.

    destinations : paths (or a dict of them) about to be written. inputs : paths of files that
    must only be read (:func:`texfusion_rt.mesh.input_files`). "Is" means the same file on disk
    (:func:`os.path.samefile`: through symlinks and hard links, and on a case-insensitive file
    system whatever the case), so a destination that does not exist yet is never one.
    """
    dests = list(destinations.values()) if isinstance(destinations, dict) else list(destinations)
    inputs = [Path(p) for p in inputs]
    for dest in map(Path, dests):
        if not dest.exists():
            continue
        for src in inputs:
            try:
                same = os.path.samefile(dest, src)
            except OSError:
                continue
            if same:
                raise OutputError(f"cannot write {dest}: it is an input file ({src}), which is only ever read; "
                                  "choose another output name")


@contextlib.contextmanager
def made_folder(folder: str | os.PathLike) -> Iterator[Path]:
    """Create ``folder`` and any missing folders above it for the block; on an exception, remove
    again (if still empty) the ones this call created. OutputError when one cannot be created."""
    folder = Path(folder)
    missing = []
    cur = folder
    while not cur.exists() and cur != cur.parent:
        missing.append(cur)
        cur = cur.parent
    if cur.exists() and not cur.is_dir():
        raise OutputError(f"cannot write into {folder}: {cur} is a file, not a folder")
    try:
        for d in reversed(missing):
            d.mkdir(exist_ok=True)
    except OSError as exc:
        for d in missing:
            with contextlib.suppress(OSError):
                d.rmdir()
        raise OutputError(f"cannot create folder {folder}: {exc.strerror or exc}") from None
    try:
        yield folder
    except BaseException:
        for d in missing:  # deepest first
            with contextlib.suppress(OSError):
                d.rmdir()
        raise


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: Path) -> None:
    """Make renames in ``folder`` durable; a file system without folder fsync is left as it is."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Transaction:
    """Files written inside :func:`transaction`, waiting under their temporary names.

    ``staged``: (temporary path, destination) in the order written. :meth:`sha256` gives the
    digest of a staged destination's bytes (for a report that records them).
    """

    def __init__(self) -> None:
        self.staged: list[tuple[Path, Path]] = []

    def _stage(self, tmp: Path, dest: Path) -> None:
        if any(d == dest for _, d in self.staged):
            raise ValueError(f"{dest} is written twice in one transaction")
        self.staged.append((tmp, dest))

    def sha256(self) -> dict[str, str]:
        """Destination file name -> hex sha256 of its staged bytes, in write order."""
        return {dest.name: sha256_file(tmp) for tmp, dest in self.staged}

    def _commit(self) -> None:
        with signals_held():  # no handler between two renames
            for tmp, dest in self.staged:
                try:
                    os.replace(tmp, dest)
                except OSError as exc:
                    raise OutputError(f"cannot write {dest}: {exc.strerror or exc}") from None
        for folder in dict.fromkeys(dest.parent for _, dest in self.staged):
            _fsync_folder(folder)

    def _discard(self) -> None:
        for tmp, _ in self.staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


_TRANSACTION: contextvars.ContextVar[Transaction | None] = contextvars.ContextVar(
    "texfusion_rt_output_transaction", default=None)


@contextlib.contextmanager
def transaction() -> Iterator[Transaction]:
    """Make the atomic writes inside the block one all-or-nothing write.

    Each writer called inside leaves its file, complete and fsynced, under its temporary name;
    on leaving the block normally every staged file is renamed onto its destination in the order
    written (write the file that vouches for the others last), with SIGINT/SIGTERM/SIGHUP held
    back during the renames, and the folders are fsynced. On any exception, KeyboardInterrupt
    included, every temporary is removed and no destination has been touched. Only a crash of
    the machine or SIGKILL between two renames can leave some destinations new and others old
    (plus the unrenamed ``.NAME.*.tmp*`` files).
    """
    if _TRANSACTION.get() is not None:
        raise ValueError("output transactions do not nest")
    txn = Transaction()
    token = _TRANSACTION.set(txn)
    try:
        yield txn
        _TRANSACTION.reset(token)
        token = None
        txn._commit()
    finally:
        if token is not None:
            _TRANSACTION.reset(token)
        txn._discard()


# ---------------------------------------------------------------------------------------------
# advisory lock beside the outputs

try:
    import fcntl
except ImportError:  # pragma: no cover - not on POSIX: no lock
    fcntl = None  # type: ignore[assignment]

# (lock path, thread id) -> depth, for the locks this process holds
_LOCKS_HELD: dict[tuple[str, int], int] = {}


def output_stem(path: str | os.PathLike) -> Path:
    """The stem ``OUT`` of a set of outputs named by ``OUT`` or by one of its ``OUT.glb``,
    ``OUT.obj``, ``OUT.json``."""
    stem = Path(path)
    return stem.with_suffix("") if stem.suffix.lower() in (".glb", ".obj", ".json") else stem


@contextlib.contextmanager
def output_lock(stem: str | os.PathLike, wait: bool = True) -> Iterator[Path]:
    """Hold the advisory lock ``STEM.lock`` (``fcntl.flock``, exclusive) for the block.

    Two processes that write the same output stem serialize on it: with ``wait`` the caller
    blocks until the other is done, without it :class:`OutputError` says that another process
    is writing ``STEM``. Re-entering in the thread that holds it is a no-op. The lock file holds
    the owner's pid and is removed on release (a file left by a killed process is harmless: the
    kernel drops its lock, and the next writer takes and removes it).
    """
    stem = Path(stem)
    path = stem.with_name(stem.name + ".lock")
    key = (os.path.abspath(path), threading.get_ident())
    if fcntl is None or key in _LOCKS_HELD:
        _LOCKS_HELD[key] = _LOCKS_HELD.get(key, 0) + 1
        try:
            yield path
        finally:
            _LOCKS_HELD[key] -= 1
            if not _LOCKS_HELD[key]:
                del _LOCKS_HELD[key]
        return
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as exc:
            raise OutputError(f"cannot write {stem}: cannot create lock {path}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            owner = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            raise OutputError(f"cannot write {stem}: another process{f' (pid {owner})' if owner else ''} "
                              f"is writing it (lock {path})") from None
        except OSError as exc:  # a file system without flock (some network mounts): write unlocked
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)  # nobody can hold a lock on this file system
            log.warning("%s: cannot lock (%s); writing without the lock", path, exc.strerror or exc)
            yield path
            return
        except BaseException:
            os.close(fd)
            raise
        # the previous holder removes the file on release: if it did so after our open, the lock
        # we hold is on a file nobody else will find; take the one at the path instead
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    _LOCKS_HELD[key] = 1
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        yield path
    finally:
        del _LOCKS_HELD[key]
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still holding it (see the inode check above)
        os.close(fd)


@contextlib.contextmanager
def atomic_paths(*paths: str | os.PathLike) -> Iterator[list[Path]]:
    """Temporary paths to write, renamed onto ``paths`` (in the given order) on success.

    Yields one temporary :class:`~pathlib.Path` per destination, each in its destination's folder
    (``.<name>.<random>.tmp<ext>``). On leaving the block normally each is fsynced and renamed
    onto its destination with :func:`os.replace`, in order (so a reader that sees the last file
    sees the others complete), or, inside a :func:`transaction`, staged there for its renames;
    on any exception, KeyboardInterrupt included, all temporaries are removed and the exception
    propagates. File mode follows the umask, as a plain ``open`` would.
    """
    dests = [Path(p) for p in paths]
    temps: list[Path] = []
    txn = _TRANSACTION.get()
    staged = False
    try:
        for dest in dests:
            check_destination(dest)
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{dest.stem}.", suffix=f".tmp{dest.suffix}", dir=dest.parent)
            except OSError as exc:
                raise OutputError(f"cannot write {dest}: {exc.strerror or exc}") from None
            os.close(fd)
            temps.append(Path(tmp))
        yield temps
        mode = 0o666 & ~_umask()
        for tmp, dest in zip(temps, dests):
            if not tmp.exists():
                raise OutputError(f"cannot write {dest}: the writer produced no file")
            os.chmod(tmp, mode)
            try:
                _fsync_file(tmp)  # disk full can surface only here (delayed allocation)
            except OSError as exc:
                raise OutputError(f"cannot write {dest}: {exc.strerror or exc}") from None
        if txn is not None:
            for tmp, dest in zip(temps, dests):
                txn._stage(tmp, dest)
            staged = True
            return
        for tmp, dest in zip(temps, dests):
            try:
                os.replace(tmp, dest)
            except OSError as exc:
                raise OutputError(f"cannot write {dest}: {exc.strerror or exc}") from None
        for folder in dict.fromkeys(d.parent for d in dests):
            _fsync_folder(folder)
    except OSError as exc:
        names = ", ".join(str(d) for d in dests)
        raise OutputError(f"cannot write {names}: {exc.strerror or exc}") from None
    finally:
        if not staged:
            for tmp in temps:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` atomically; returns the destination path."""
    dest = Path(path)
    with atomic_paths(dest) as (tmp,):
        tmp.write_bytes(data)
    return dest


# ---------------------------------------------------------------------------------------------
# JSON


def jsonable(obj: Any) -> Any:
    """``obj`` as :func:`write_json` writes it and JSON reads it back: plain values for numpy
    scalars and arrays, paths, tuples (lists) and dicts (string keys); non-finite floats become
    None (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON")


def write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Write ``obj`` as UTF-8 JSON atomically (numpy values converted, NaN/inf -> null)."""
    text = json.dumps(jsonable(obj), indent=indent, ensure_ascii=False, allow_nan=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


# ---------------------------------------------------------------------------------------------
# images


def _as_hwc(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"image has shape {np.shape(image)}; expected (H, W) or (H, W, C) with C in 1..4")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ValueError("image has NaN or infinite values")
    if a.dtype.kind not in "uif" and a.dtype != np.bool_:
        raise ValueError(f"image has dtype {a.dtype}; expected an integer or float type")
    return a


def to_uint(image: np.ndarray, bits: int = 8) -> np.ndarray:
    """Image as uint8 (bits 8) or uint16 (bits 16), (H, W, C).

    Float input is taken as [0, 1] (clipped, rounded to nearest); uint8 and uint16 input is
    rescaled by its full range (x * 257 for 8 -> 16, round(x / 257) for 16 -> 8).
    """
    a = _as_hwc(image)
    if bits not in (8, 16):
        raise ValueError(f"bits={bits}; expected 8 or 16")
    top = 255 if bits == 8 else 65535
    dt = np.uint8 if bits == 8 else np.uint16
    if a.dtype == np.uint8:
        return a.copy() if bits == 8 else a.astype(np.uint16) * 257
    if a.dtype == np.uint16:
        return a.copy() if bits == 16 else ((a.astype(np.uint32) + 128) // 257).astype(np.uint8)
    f = np.clip(a.astype(np.float64), 0.0, 1.0)
    return np.floor(f * top + 0.5).astype(dt)


def to_float(image: np.ndarray) -> np.ndarray:
    """Image as float32 (H, W, C); integer input divided by its full range."""
    a = _as_hwc(image)
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float32) / 65535.0
    return a.astype(np.float32)


def _texture_format(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in TEXTURE_FORMATS:
        raise OutputError(f"cannot write texture {path}: unknown extension {ext!r}; use one of {', '.join(TEXTURE_FORMATS)}")
    return ext


def _oiio_write(tmp: Path, dest: Path, pixels: np.ndarray, fmt: str, attrs: dict[str, Any]) -> None:
    try:
        import OpenImageIO as oiio
    except ImportError:
        raise OutputError(
            f"cannot write {dest}: OpenImageIO is not installed (pip install OpenImageIO)"
        ) from None
    H, W, C = pixels.shape
    typedesc = {"uint8": oiio.UINT8, "uint16": oiio.UINT16, "half": oiio.HALF, "float": oiio.FLOAT}[fmt]
    spec = oiio.ImageSpec(W, H, C, typedesc)
    for k, v in attrs.items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise OutputError(f"cannot write {dest}: OpenImageIO has no writer for it ({oiio.geterror()})")
    try:
        if not out.open(str(tmp), spec):
            raise OutputError(f"cannot write {dest}: {out.geterror() or oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(pixels))
        # a short write (disk full) can leave ok True with only the error message to tell
        err = out.geterror()
        if not ok or err:
            raise OutputError(f"cannot write {dest}: {_first_line(err or oiio.geterror())}")
    finally:
        closed = out.close()
    err = out.geterror()
    if not closed or err:
        raise OutputError(f"cannot write {dest}: {_first_line(err or oiio.geterror()) or 'closing the file failed'}")


def _first_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    return lines[0] if lines else ""


def _texture_pixels(path: Path, image: np.ndarray, bits: int | None) -> tuple[np.ndarray, str, dict[str, Any]]:
    """Encode choice for a texture file: (pixels, OIIO format name, attributes)."""
    ext = _texture_format(path)
    a = _as_hwc(image)
    if ext == ".png":
        if bits is None:
            bits = 16 if a.dtype == np.uint16 else 8
        if bits not in (8, 16):
            raise OutputError(f"cannot write {path}: PNG holds 8 or 16 bits per channel, not {bits}")
        return to_uint(a, bits), "uint8" if bits == 8 else "uint16", {"png:compressionLevel": 6}
    bits = 32 if bits is None else bits
    if bits not in (16, 32):
        raise OutputError(f"cannot write {path}: EXR holds 16 (half) or 32 (float) bits per channel, not {bits}")
    return to_linear(a), "half" if bits == 16 else "float", {"compression": "zip"}


def to_linear(image: np.ndarray) -> np.ndarray:
    """sRGB-encoded image (as :func:`to_float` takes it) -> linear float32 (H, W, C): the colour
    channels (the first 3, or the first of grey and grey + alpha) through the sRGB decoding
    curve, alpha unchanged. Values above 1 follow the curve's formula (EXR keeps them)."""
    a = to_float(image)
    colour = 1 if a.shape[2] in (1, 2) else 3
    out = a.copy()
    out[..., :colour] = srgb_to_linear(a[..., :colour]).astype(np.float32)
    return out


def write_texture(path: str | os.PathLike, image: np.ndarray, bits: int | None = None) -> Path:
    """Write a texture or image through OpenImageIO, format by extension, atomically.

    Parameters
    ----------
    path : ``.png`` (8 or 16 bits per channel, integer) or ``.exr`` (16-bit half or 32-bit float).
    image : (H, W) or (H, W, C) with C in 1..4; uint8, uint16 or float in [0, 1] (module doc),
        sRGB-encoded: a PNG stores it as is, an EXR linear (:func:`to_linear`).
    bits : 8 | 16 for PNG (default 8, or 16 for uint16 input); 16 | 32 for EXR (default 32).

    Returns the destination path.
    """
    dest = Path(path)
    pixels, fmt, attrs = _texture_pixels(dest, image, bits)
    with atomic_paths(dest) as (tmp,):
        _oiio_write(tmp, dest, pixels, fmt, attrs)
    return dest


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image with OpenImageIO: (H, W, C) in the file's native type (uint8, uint16 or
    float32; half is returned as float32)."""
    import OpenImageIO as oiio

    p = Path(path)
    inp = oiio.ImageInput.open(str(p))
    if inp is None:
        raise OutputError(f"cannot read {p}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        fmt = {oiio.UINT8: "uint8", oiio.UINT16: "uint16"}.get(spec.format.basetype, "float")
        data = inp.read_image(0, 0, 0, spec.nchannels, fmt)
    finally:
        inp.close()
    if data is None:
        raise OutputError(f"cannot read {p}: {oiio.geterror()}")
    return np.asarray(data).reshape(spec.height, spec.width, spec.nchannels)


def tile_images(
    images: Sequence[np.ndarray],
    cols: int | None = None,
    gap: int = 4,
    background: float = 1.0,
) -> np.ndarray:
    """Tile images into a grid, row by row (left to right, top to bottom).

    images : n images (h_i, w_i, C_i), uint8/uint16/float in [0, 1]; each is placed at the top-left
    of its cell (cells are as large as the largest image), grey ones (C = 1) are repeated to RGB,
    alpha is dropped. cols : default ``ceil(sqrt(n))``. gap : texels between cells and around.
    background : grey level of the gaps. Returns (H, W, 3) float32.
    """
    if len(images) == 0:
        raise ValueError("no images to tile")
    imgs = []
    for im in images:
        f = to_float(im)
        f = np.repeat(f[:, :, :1], 3, axis=2) if f.shape[2] < 3 else f[:, :, :3]
        imgs.append(f)
    n = len(imgs)
    cols = int(cols) if cols else int(math.ceil(math.sqrt(n)))
    cols = max(1, min(cols, n))
    rows = -(-n // cols)
    ch = max(im.shape[0] for im in imgs)
    cw = max(im.shape[1] for im in imgs)
    out = np.full((rows * ch + (rows + 1) * gap, cols * cw + (cols + 1) * gap, 3), background, np.float32)
    for i, im in enumerate(imgs):
        r, c = divmod(i, cols)
        y, x = gap + r * (ch + gap), gap + c * (cw + gap)
        out[y : y + im.shape[0], x : x + im.shape[1]] = im
    return out


def write_views_grid(
    path: str | os.PathLike,
    views: Sequence[np.ndarray],
    cols: int | None = None,
    gap: int = 4,
) -> Path:
    """Write decoded views (each (h, w, 3), uint8 or float in [0, 1]) as one 8-bit PNG grid."""
    return write_texture(path, tile_images(views, cols=cols, gap=gap), bits=8)


# ---------------------------------------------------------------------------------------------
# meshes


def _check_textured_mesh(vertices, faces, uv, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    t = np.asarray(uv, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"{path.name}: vertices have shape {v.shape}; expected (n, 3), n >= 1")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{path.name}: faces have shape {f.shape} dtype {f.dtype}; expected (m, 3) integers, m >= 1")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{path.name}: face index out of range 0..{len(v) - 1}")
    if t.shape != (len(v), 2):
        raise ValueError(f"{path.name}: uv has shape {t.shape}; expected one (u, v) per vertex, ({len(v)}, 2)")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(t))):
        raise ValueError(f"{path.name}: vertices or uv contain NaN or infinite values")
    return v, f.astype(np.int64), t


def write_glb(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    *,
    normals: np.ndarray | bool = True,
) -> Path:
    """Write one textured mesh as binary glTF 2.0, atomically.

    One mesh, one primitive (POSITION, NORMAL, TEXCOORD_0, indices), one PBR material
    (metallic 0, roughness 1, double-sided off) whose base-colour texture is ``texture``,
    embedded as 8-bit PNG, sRGB-encoded (glTF's ``baseColorTexture`` is sRGB by the spec, so
    the values go in as given, whatever ``output.texture_format`` the OBJ's texture has).
    Written with trimesh's glTF exporter, which stores ``v`` flipped as glTF wants (origin
    top-left) and flips it back on load, so the file re-opens in trimesh with the same UVs.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    uv : (n, 2) float
        One UV per vertex (module convention); a UV seam needs duplicated vertices, as xatlas
        returns them.
    texture : (H, W, 3 or 4) uint8, uint16 or float in [0, 1]
    normals : (n, 3) float, True (default: :func:`smooth_normals`) or False (none written)
    """
    dest = Path(path)
    v, f, t = _check_textured_mesh(vertices, faces, uv, dest)
    try:
        import trimesh
        from PIL import Image
    except ImportError as exc:
        raise OutputError(f"cannot write {dest}: {exc.name} is not installed (pip install trimesh pillow)") from None
    tex = to_uint(texture, 8)
    if tex.shape[2] < 3:
        tex = np.repeat(tex[:, :, :1], 3, axis=2)
    image = Image.fromarray(np.ascontiguousarray(tex))
    material = trimesh.visual.material.PBRMaterial(
        name="texfusion",
        baseColorTexture=image,
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    kwargs = {}
    if normals is True:
        kwargs["vertex_normals"] = smooth_normals(v, f)
    elif normals is not False:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != v.shape:
            raise ValueError(f"{dest.name}: normals have shape {nrm.shape}; expected {v.shape}")
        kwargs["vertex_normals"] = nrm
    mesh = trimesh.Trimesh(
        vertices=v,
        faces=f,
        visual=trimesh.visual.TextureVisuals(uv=t, material=material),
        process=False,
        validate=False,
        **kwargs,
    )
    data = trimesh.exchange.gltf.export_glb(mesh, include_normals=normals is not False)
    return write_bytes(dest, data)


def _fmt_rows(prefix: str, rows: np.ndarray, fmt: str) -> str:
    if len(rows) == 0:
        return ""
    line = prefix + " " + " ".join([fmt] * rows.shape[1]) + "\n"
    return (line * len(rows)) % tuple(rows.ravel().tolist())


def write_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray,
    texture: np.ndarray,
    *,
    texture_name: str | None = None,
    bits: int | None = None,
    normals: np.ndarray | bool = True,
) -> tuple[Path, Path, Path]:
    """Write ``OUT.obj`` + ``OUT.mtl`` + texture image beside it, each atomically.

    The OBJ names its MTL (``mtllib OUT.mtl``), the MTL its texture (``map_Kd OUT.png``), both by
    file name relative to the OBJ's folder, so the three files can be moved together. OBJ's UV
    convention is the module's (v up), so ``vt`` rows are the UVs as given. Renames go texture,
    MTL, OBJ: an OBJ on disk always has its MTL and texture complete.

    Parameters
    ----------
    path : the ``.obj`` destination
    vertices, faces, uv, texture, normals : as :func:`write_glb` (``vn`` rows when normals)
    texture_name : file name of the texture image, default ``<stem>.png``; ``.png`` or ``.exr``
    bits : texture bits per channel (:func:`write_texture`)

    Returns (obj path, mtl path, texture path).
    """
    dest = Path(path)
    if dest.suffix.lower() != ".obj":
        raise OutputError(f"cannot write {dest}: an OBJ file name must end in .obj")
    v, f, t = _check_textured_mesh(vertices, faces, uv, dest)
    stem = dest.stem
    tex_name = texture_name or f"{stem}.png"
    if Path(tex_name).name != tex_name:
        raise OutputError(f"cannot write {dest}: texture name {tex_name!r} must be a plain file name")
    tex_path = dest.with_name(tex_name)
    mtl_path = dest.with_name(f"{stem}.mtl")
    pixels, fmt, attrs = _texture_pixels(tex_path, texture, bits)

    mtl = (
        "# texfusion-rt\n"
        "newmtl texfusion\n"
        "Ka 1.000000 1.000000 1.000000\n"
        "Kd 1.000000 1.000000 1.000000\n"
        "Ks 0.000000 0.000000 0.000000\n"
        "d 1.000000\n"
        "illum 1\n"
        f"map_Kd {tex_name}\n"
    )
    idx = f + 1
    parts = [
        "# texfusion-rt\n",
        f"mtllib {mtl_path.name}\n",
        "o texfusion\n",
        _fmt_rows("v", v, "%.7g"),
        _fmt_rows("vt", t, "%.7g"),
    ]
    if normals is not False:
        nrm = smooth_normals(v, f) if normals is True else np.asarray(normals, dtype=np.float64)
        if nrm.shape != v.shape:
            raise ValueError(f"{dest.name}: normals have shape {nrm.shape}; expected {v.shape}")
        parts.append(_fmt_rows("vn", nrm, "%.6f"))
    # Position, UV and normal share one index per corner: "f a/a/a b/b/b c/c/c" (1-based).
    per_corner = 3 if normals is not False else 2
    corner = np.repeat(idx, per_corner, axis=1)
    slot = "/".join(["%d"] * per_corner)
    parts += ["usemtl texfusion\n", ((f"f {slot} {slot} {slot}\n") * len(idx)) % tuple(corner.ravel().tolist())]
    obj_text = "".join(parts)

    with atomic_paths(tex_path, mtl_path, dest) as (tmp_tex, tmp_mtl, tmp_obj):
        _oiio_write(tmp_tex, tex_path, pixels, fmt, attrs)
        tmp_mtl.write_text(mtl, encoding="utf-8")
        tmp_obj.write_text(obj_text, encoding="utf-8")
    return dest, mtl_path, tex_path
