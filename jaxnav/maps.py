"""Real site maps as grids: ROS map_server import / export, point-cloud projection, reachability.

Every importer returns a host-side :class:`GridMap` (numpy) in the :mod:`jaxnav.occupancy`
convention: ``occupied[row, col]``, row 0 at the *lowest* y, ``origin`` the world position of the
lower-left corner of cell ``(0, 0)``. :meth:`GridMap.to_occupancy_grid` gives the same
:class:`~jaxnav.occupancy.OccupancyGrid` that :func:`envs.site_layout.layout_occupancy` gives for a
generated layout, so consumers (collision checks, DWA, the feasibility check) do not care where the
map came from.

**Unknown space is an obstacle.** A :class:`GridMap` keeps ``unknown`` apart from ``occupied`` (so a
ROS map round-trips in trinary form), but :attr:`GridMap.blocked` and every conversion to an
``OccupancyGrid`` or reachability check treat unknown cells as occupied: the rover must never plan
through space nobody has seen.

ROS map_server (YAML + PGM/PNG/...), the semantics of ``map_server``'s ``image_loader``:

* ``image`` (path relative to the YAML file), ``resolution`` (m/cell), ``origin`` ``[x, y, yaw]``
  (pose of the lower-left pixel) are required; ``negate`` (0), ``occupied_thresh`` (0.65),
  ``free_thresh`` (0.196) and ``mode`` (``trinary``) default to map_saver's values.
* Per pixel: ``p = mean of the colour channels`` (alpha excluded), ``p = 255 - p`` if ``negate``,
  ``occ = (255 - p) / 255``; ``occ > occupied_thresh`` is occupied, ``occ < free_thresh`` free,
  anything between is unknown (``trinary``) or an intermediate cost (``scale``), which we also keep
  as unknown, i.e. not free. In ``scale`` mode a transparent pixel (alpha < 255) is unknown. In
  ``raw`` mode the pixel is the occupancy value itself: 0..100 compared with the thresholds x 100,
  above 100 (e.g. 255 = -1) unknown.
* Image row 0 is the *top* of the map (largest y): rows are flipped on import and export.
* A non-zero ``yaw`` (many ROS tools ignore it) is honoured by nearest-cell resampling onto an
  axis-aligned grid covering the rotated map; cells outside the original map are unknown.
* Export (:func:`write_ros_map`) writes map_saver's trinary PGM: occupied 0, free 254, unknown 205.

Point clouds (PCD via ``pypcd4``, PLY via ``plyfile``; ``pip install jaxnav[maps]``) are projected
with a height band (:func:`project_point_cloud`): the floor height is estimated as the lowest dense
horizontal layer of points (or given), floor and overhead points (above the robot's height) are
dropped, points from ``min_height`` (0.08 m: the paper's lowest hand tools) to ``max_height`` mark
obstacles, points clearly below the floor (a drop-off seen into) mark obstacles, and every cell of
the scanned region without a floor return (a hole, a slab edge, or space nobody scanned) is an
obstacle too.

Reachability (JAX, jittable, vmappable): :func:`traversable` inflates occupied cells by a robot
radius with the exact distance transform, :func:`flood_fill` grows a 4-connected reachable set on a
boolean grid inside a ``lax.while_loop``, :func:`reachable_points` combines them for a start and a
set of goals. :mod:`envs.site_layout` uses them for its feasibility check.

Every malformed or inconsistent input raises ``ValueError`` naming the file and the problem. The sizes a
header declares (PCD ``POINTS`` / ``WIDTH`` / ``HEIGHT``, PLY element counts, a ``.npy`` shape) are checked
against the data the file holds and bounded by :data:`MAX_CLOUD_POINTS` before anything is allocated. Numbers
in a map YAML may be decimal strings (YAML 1.1 reads ``5e-2`` as one).
"""

from __future__ import annotations

import dataclasses
import math
import re
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxnav.occupancy import OccupancyGrid, distance_transform, make_occupancy_grid
from jaxnav.types import Array

ROS_OCCUPIED, ROS_FREE, ROS_UNKNOWN = 0, 254, 205  # map_saver's trinary pixel values
DEFAULT_OCCUPIED_THRESH, DEFAULT_FREE_THRESH = 0.65, 0.196
POINT_CLOUD_SUFFIXES = (".pcd", ".ply", ".npy", ".xyz")
ROS_MAP_SUFFIXES = (".yaml", ".yml")
MAX_MAP_CELLS = 2**26  # 67 M cells: 3.4 km x 1 km at 0.05 m
MAX_CLOUD_POINTS = 100_000_000  # 2.4 GB as float64 x, y, z; a site scan holds a few million
MAX_PCD_ROW_BYTES = 65536  # SIZE x COUNT of one PCD point (x, y, z, intensity, ...: tens)


# ---------------------------------------------------------------------------------------------
# The host-side map.


@dataclasses.dataclass(frozen=True, eq=False)
class GridMap:
    """A host-side (numpy) grid map in the :mod:`jaxnav.occupancy` convention (row 0 = lowest y).

    ``occupied`` and ``unknown`` are disjoint boolean ``(H, W)`` masks; ``info`` carries importer
    diagnostics (floor height, cell counts, the source's metadata).
    """

    occupied: np.ndarray
    unknown: np.ndarray
    resolution: float
    origin: tuple[float, float]
    source: str = ""
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        occupied = np.asarray(self.occupied, bool)
        unknown = np.asarray(self.unknown, bool)
        where = self.source or "grid map"
        if occupied.ndim != 2 or min(occupied.shape) == 0:
            raise ValueError(f"{where}: occupancy must be a non-empty 2-D grid, got shape {occupied.shape}")
        if unknown.shape != occupied.shape:
            raise ValueError(f"{where}: unknown mask shape {unknown.shape} != occupancy shape {occupied.shape}")
        resolution = float(self.resolution)
        if not (math.isfinite(resolution) and resolution > 0):
            raise ValueError(f"{where}: resolution must be a positive finite number, got {self.resolution}")
        origin = tuple(float(v) for v in np.asarray(self.origin, float).reshape(-1))
        if len(origin) != 2 or not all(map(math.isfinite, origin)):
            raise ValueError(f"{where}: origin must be a finite (x, y) pair, got {self.origin}")
        object.__setattr__(self, "occupied", occupied)
        object.__setattr__(self, "unknown", unknown & ~occupied)
        object.__setattr__(self, "resolution", resolution)
        object.__setattr__(self, "origin", origin)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def blocked(self) -> np.ndarray:
        """Cells the robot must not enter: occupied or unknown."""
        return self.occupied | self.unknown

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the map in world metres."""
        rows, cols = self.shape
        x0, y0 = self.origin
        return x0, x0 + cols * self.resolution, y0, y0 + rows * self.resolution

    def world_to_cell(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """``(row, col)`` integer indices of the cells containing world points ``xy`` (..., 2)."""
        xy = np.asarray(xy, float)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(int)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(int)
        return row, col

    def to_occupancy_grid(self) -> OccupancyGrid:
        """The :class:`~jaxnav.occupancy.OccupancyGrid` (with distance field); unknown = occupied."""
        return make_occupancy_grid(self.blocked, self.resolution, self.origin)

    @classmethod
    def from_occupancy_grid(cls, grid: OccupancyGrid, source: str = "") -> GridMap:
        occupied = np.asarray(jax.device_get(grid.occupied), bool)
        return cls(occupied, np.zeros_like(occupied), float(grid.resolution), tuple(np.asarray(grid.origin)), source)


def _as_grid_map(grid) -> GridMap:
    if isinstance(grid, GridMap):
        return grid
    if isinstance(grid, OccupancyGrid):
        if np.ndim(grid.occupied) != 2:
            raise ValueError(f"expected one (unbatched) OccupancyGrid, got occupancy shape {np.shape(grid.occupied)}")
        return GridMap.from_occupancy_grid(grid)
    raise TypeError(f"expected a GridMap or an OccupancyGrid, got {type(grid).__name__}")


# ---------------------------------------------------------------------------------------------
# Images, through Pillow: PGM (P5 / P2, 8- or 16-bit) and every other format map_server reads.


def _pillow():
    try:
        from PIL import Image
    except ImportError:
        raise ValueError("reading and writing map images needs Pillow (pip install pillow)") from None
    return Image


def _open_image(path: Path, formats=None):
    """``Image.open`` (the header only) refusing more than :data:`MAX_MAP_CELLS` pixels before they are read."""
    import warnings

    Image = _pillow()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below, with the file named
        try:
            image = Image.open(path, formats=formats)
        except Image.DecompressionBombError:
            image = None
    if image is None or image.size[0] * image.size[1] > MAX_MAP_CELLS:
        size = "" if image is None else f" ({image.size[0]} x {image.size[1]})"
        if image is not None:
            image.close()
        raise ValueError(f"{path}: the image header declares more than {MAX_MAP_CELLS:,} pixels{size}")
    return image


def _pgm_maxval(image) -> int:
    """The header's maxval of a PGM opened by Pillow (before ``load``): its decoder's last argument, or 255 /
    65535 for the raw 8- / 16-bit decoder Pillow picks when maxval is one of those."""
    args = image.tile[0].args
    if isinstance(args, tuple):
        return int(args[-1])
    return 65535 if args == "I;16B" else 255


def read_pgm(path) -> tuple[np.ndarray, int]:
    """Read a binary (P5) or ASCII (P2) PGM. Returns ``(pixels (H, W) as stored, maxval)``.

    Pillow rescales a maxval other than 255 / 65535 to the full 8- / 16-bit range; the stored values are
    recovered exactly from that (``round(v / maxval * full)`` is one-to-one for ``maxval <= full``)."""
    path = Path(path)
    try:
        with path.open("rb") as file:
            magic = file.read(2)
    except OSError as error:
        raise ValueError(f"{path}: cannot read the image: {error.strerror or error}") from None
    if magic not in (b"P5", b"P2"):
        raise ValueError(f"{path}: not a PGM image (magic {magic!r}, expected P5 or P2)")
    try:
        image = _open_image(path, formats=["PPM"])
    except ValueError as error:  # Pillow's header parser
        if str(error).startswith(str(path)):
            raise
        if "EOF" in str(error):
            raise ValueError(f"{path}: truncated PGM header (need width, height and maxval)") from None
        raise ValueError(f"{path}: bad PGM header: {error}") from None
    except OSError as error:  # UnidentifiedImageError among them (a zero size)
        raise ValueError(f"{path}: not a readable PGM image: {error}") from None
    with image:
        width, height = image.size
        maxval = _pgm_maxval(image)
        offset = image.tile[0].offset
        try:
            image.load()
        except (OSError, ValueError) as error:
            if magic == b"P5":
                itemsize = 1 if maxval < 256 else 2
                held = path.stat().st_size - offset
                if held < width * height * itemsize:
                    raise ValueError(
                        f"{path}: size mismatch: header says {width} x {height} ({width * height * itemsize} bytes of "
                        f"pixels) but the file holds {held}"
                    ) from None
            elif "not enough image data" in str(error):
                raise ValueError(
                    f"{path}: size mismatch: header says {width} x {height} = {width * height} pixels, "
                    "the raster holds fewer"
                ) from None
            raise ValueError(f"{path}: bad PGM raster: {error}") from None
        pixels = np.asarray(image)
        full = 65535 if image.mode == "I" else 255
    if maxval != full:
        pixels = np.rint(pixels.astype(np.float64) * (maxval / full))
    return pixels.astype(np.uint16 if maxval > 255 else np.uint8), maxval


def write_pgm(path, pixels) -> Path:
    """Write an 8-bit binary PGM (P5); ``pixels`` is ``(H, W)`` with row 0 the top of the image."""
    pixels = np.asarray(pixels)
    if pixels.ndim != 2 or pixels.dtype != np.uint8:
        raise ValueError(f"{path}: write_pgm needs a 2-D uint8 array, got {pixels.dtype} {pixels.shape}")
    path = Path(path)
    image = _pillow().fromarray(np.ascontiguousarray(pixels))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        image.save(path, format="PPM")
    except OSError as error:
        raise ValueError(f"{path}: cannot write the image: {error.strerror or error}") from None
    return path


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(grey (H, W) float on 0..255, alpha (H, W) on 0..255 or None)``; row 0 = top of the image."""
    if not path.is_file():
        raise ValueError(f"{path}: image file missing")
    with path.open("rb") as file:
        magic = file.read(2)
    if path.suffix.lower() in (".pgm", ".pnm") or magic in (b"P5", b"P2"):
        pixels, maxval = read_pgm(path)
        return pixels.astype(np.float64) * (255.0 / maxval), None
    try:
        with _open_image(path) as image:
            image.load()
            bands = image.getbands()
            if image.mode.startswith("I"):  # 16- / 32-bit greyscale: rescale 16-bit ranges to 0..255
                array = np.asarray(image, np.float64)
                wide = image.mode.startswith("I;16") or array.max(initial=0) > 255
                return array * (255.0 / 65535.0) if wide else array, None
            if image.mode not in ("L", "LA", "RGB", "RGBA"):
                image = image.convert("RGBA" if "A" in bands else "RGB")
            array = np.asarray(image, np.float64)
    except (OSError, SyntaxError) as error:
        raise ValueError(f"{path}: cannot read the image: {error}") from None
    if array.ndim == 2:
        return array, None
    has_alpha = array.shape[-1] in (2, 4)
    colour = array[..., :-1] if has_alpha else array
    return colour.mean(axis=-1), (array[..., -1] if has_alpha else None)


# ---------------------------------------------------------------------------------------------
# ROS map_server.


_DECIMAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _yaml_number(yaml_path: Path, key: str, value, lo=None, hi=None, positive=False) -> float:
    """A number from a map YAML, range-checked. A decimal string counts too: PyYAML (YAML 1.1) reads an
    exponent without a dot, ``5e-2``, as a string."""
    if isinstance(value, str) and _DECIMAL.fullmatch(value.strip()):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{yaml_path}: {key!r} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{yaml_path}: {key!r} must be finite, got {value}")
    if positive and value <= 0:
        raise ValueError(f"{yaml_path}: bad {key!r}: must be positive, got {value}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ValueError(f"{yaml_path}: bad {key!r}: must be in [{lo}, {hi}], got {value}")
    return value


def _yaml_error_text(error) -> str:
    """A PyYAML error in one line: ``line L, column C: not valid YAML: PROBLEM (CONTEXT)`` (1-based)."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None) or str(error).strip().splitlines()[0]
    context, start = getattr(error, "context", None), getattr(error, "context_mark", None)
    if context and start is not None:
        context += f" from line {start.line + 1}, column {start.column + 1}"
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}not valid YAML: {problem}" + (f" ({context})" if context else "")


def read_ros_map(yaml_path) -> GridMap:
    """Load a ROS map_server map (YAML + image) as a :class:`GridMap` (semantics in the module doc)."""
    import yaml

    yaml_path = Path(yaml_path)
    try:
        text = yaml_path.read_text()
    except OSError as error:
        raise ValueError(f"{yaml_path}: cannot read the map YAML: {error.strerror or error}") from None
    try:
        meta = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ValueError(f"{yaml_path}: {_yaml_error_text(error)}") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{yaml_path}: a map YAML must be a mapping with keys image, resolution, origin")
    missing = [key for key in ("image", "resolution", "origin") if key not in meta]
    if missing:
        raise ValueError(f"{yaml_path}: missing required keys {missing}")
    resolution = _yaml_number(yaml_path, "resolution", meta["resolution"], positive=True)
    origin = meta["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) not in (2, 3):
        raise ValueError(f"{yaml_path}: 'origin' must be a list [x, y, yaw], got {origin!r}")
    origin = [_yaml_number(yaml_path, f"origin[{i}]", v) for i, v in enumerate(origin)] + [0.0] * (3 - len(origin))
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise ValueError(f"{yaml_path}: 'negate' must be 0 or 1, got {negate!r}")
    occupied_thresh = meta.get("occupied_thresh", DEFAULT_OCCUPIED_THRESH)
    occupied_thresh = _yaml_number(yaml_path, "occupied_thresh", occupied_thresh, 0, 1)
    free_thresh = _yaml_number(yaml_path, "free_thresh", meta.get("free_thresh", DEFAULT_FREE_THRESH), 0, 1)
    if free_thresh >= occupied_thresh:
        raise ValueError(f"{yaml_path}: free_thresh ({free_thresh}) must be below occupied_thresh ({occupied_thresh})")
    mode = str(meta.get("mode", "trinary")).lower()
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"{yaml_path}: 'mode' must be trinary, scale or raw, got {meta.get('mode')!r}")
    if not isinstance(meta["image"], str) or not meta["image"].strip():
        raise ValueError(f"{yaml_path}: 'image' must be a file name, got {meta['image']!r}")
    image_path = Path(meta["image"])
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    if not image_path.is_file():
        raise ValueError(f"{yaml_path}: image file missing: {image_path}")

    grey, alpha = _read_image(image_path)
    if negate:
        grey = 255.0 - grey
    if mode == "raw":
        value = np.rint(grey)
        unknown = value > 100
        occupied = ~unknown & (value > occupied_thresh * 100)
        free = ~unknown & (value < free_thresh * 100)
    else:
        occ = (255.0 - grey) / 255.0
        occupied = occ > occupied_thresh
        free = occ < free_thresh
        if mode == "scale" and alpha is not None:
            transparent = alpha < 255
            occupied &= ~transparent
            free &= ~transparent
    unknown = ~(occupied | free)
    # Image row 0 is the top of the map; our row 0 is the lowest y.
    occupied, unknown = np.flipud(occupied), np.flipud(unknown)
    info = {
        "yaml": str(yaml_path),
        "image": str(image_path),
        "mode": mode,
        "negate": int(bool(negate)),
        "occupied_thresh": occupied_thresh,
        "free_thresh": free_thresh,
        "yaw": origin[2],
    }
    grid = GridMap(occupied, unknown, resolution, (origin[0], origin[1]), str(yaml_path), info)
    if abs(origin[2]) > 1e-9:
        grid = _resample_rotated(grid, origin[2])
    return grid


def _resample_rotated(grid: GridMap, yaw: float) -> GridMap:
    """Nearest-cell resampling of a map rotated by ``yaw`` about its origin onto an axis-aligned grid."""
    rows, cols = grid.shape
    res, (x0, y0) = grid.resolution, grid.origin
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[0, 0], [cols, 0], [0, rows], [cols, rows]], float) * res
    corners = np.stack([x0 + c * local[:, 0] - s * local[:, 1], y0 + s * local[:, 0] + c * local[:, 1]], -1)
    lo = corners.min(axis=0)
    out_cols, out_rows = (np.ceil((corners.max(axis=0) - lo) / res - 1e-9).astype(int)).tolist()
    xs = lo[0] + (np.arange(out_cols) + 0.5) * res
    ys = lo[1] + (np.arange(out_rows) + 0.5) * res
    wx, wy = np.meshgrid(xs - x0, ys - y0, indexing="xy")
    src_col = np.floor((c * wx + s * wy) / res).astype(int)
    src_row = np.floor((-s * wx + c * wy) / res).astype(int)
    inside = (src_col >= 0) & (src_col < cols) & (src_row >= 0) & (src_row < rows)
    r, k = np.clip(src_row, 0, rows - 1), np.clip(src_col, 0, cols - 1)
    occupied = inside & grid.occupied[r, k]
    unknown = ~inside | grid.unknown[r, k]
    info = {**grid.info, "resampled_from_yaw": yaw}
    return GridMap(occupied, unknown, res, (float(lo[0]), float(lo[1])), grid.source, info)


def write_ros_map(grid, yaml_path, image: str | None = None) -> tuple[Path, Path]:
    """Write a :class:`GridMap` or :class:`OccupancyGrid` as a map_server YAML + trinary PGM pair.

    ``image`` is the PGM file name next to the YAML (default: the YAML's stem + ``.pgm``). Returns
    ``(yaml_path, image_path)``. Reading the pair back with :func:`read_ros_map` gives the same
    occupied / unknown cells, resolution and origin.
    """
    grid = _as_grid_map(grid)
    yaml_path = Path(yaml_path)
    if yaml_path.suffix.lower() not in ROS_MAP_SUFFIXES:
        raise ValueError(f"{yaml_path}: a ROS map file name must end in .yaml")
    image_name = image or yaml_path.with_suffix(".pgm").name
    pixels = np.full(grid.shape, ROS_FREE, np.uint8)
    pixels[grid.unknown] = ROS_UNKNOWN
    pixels[grid.occupied] = ROS_OCCUPIED
    image_path = write_pgm(yaml_path.parent / image_name, np.flipud(pixels))
    lines = [
        f"image: {image_name}",
        "mode: trinary",
        f"resolution: {grid.resolution!r}",
        f"origin: [{grid.origin[0]!r}, {grid.origin[1]!r}, 0.0]",
        "negate: 0",
        f"occupied_thresh: {DEFAULT_OCCUPIED_THRESH}",
        f"free_thresh: {DEFAULT_FREE_THRESH}",
    ]
    try:
        yaml_path.write_text("\n".join(lines) + "\n")
    except OSError as error:
        raise ValueError(f"{yaml_path}: cannot write the map YAML: {error.strerror or error}") from None
    return yaml_path, image_path


# ---------------------------------------------------------------------------------------------
# Point clouds.


def read_point_cloud(path) -> np.ndarray:
    """Read ``(N, 3)`` float64 x, y, z from a PCD (pypcd4), PLY (plyfile), ``.npy`` or ``.xyz`` file.

    Raises ``ValueError`` naming the file for a missing file, an unreadable one, missing x / y / z
    fields, an empty cloud or non-finite coordinates.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in POINT_CLOUD_SUFFIXES:
        raise ValueError(f"{path}: unknown point-cloud format {suffix!r} (expected one of {POINT_CLOUD_SUFFIXES})")
    if not path.is_file():
        raise ValueError(f"{path}: point-cloud file missing")
    try:
        if suffix == ".pcd":
            points = _read_pcd(path)
        elif suffix == ".ply":
            points = _read_ply(path)
        elif suffix == ".npy":
            points = _read_npy(path)
        else:
            points = np.loadtxt(path, ndmin=2)[:, :3]
    except ValueError as error:
        if str(error).startswith(str(path)):
            raise
        raise ValueError(f"{path}: cannot read the point cloud: {error}") from None
    except (OSError, KeyError, IndexError, EOFError, TypeError) as error:
        raise ValueError(f"{path}: cannot read the point cloud: {error!r}") from None
    return check_points(points, str(path))


def _too_many_points(path: Path, points: int) -> None:
    if points > MAX_CLOUD_POINTS:
        raise ValueError(
            f"{path}: the header declares {points:,} points, more than the {MAX_CLOUD_POINTS:,} a map import "
            "reads; downsample the cloud first"
        )


def _pcd_header(path: Path) -> dict:
    """Parse and check a PCD header against the data the file holds, before anything is allocated.

    Returns ``points``, ``data`` (the encoding) and ``row_bytes``. ``POINTS`` must equal ``WIDTH x HEIGHT``,
    be at most :data:`MAX_CLOUD_POINTS`, and match the data: exactly for ``binary`` and
    ``binary_compressed``, at least two bytes a value for ``ascii`` (the rows are counted after reading).
    """
    header = {}
    with path.open("rb") as file:
        for _ in range(64):  # a PCD header is 10 lines and comments
            line = file.readline(4096).decode("latin-1").strip()
            if line and not line.startswith("#"):
                key, *values = line.split()
                header[key.upper()] = values
                if key.upper() == "DATA":
                    break
        offset = file.tell()
        block = file.read(8)
    if "DATA" not in header:
        raise ValueError(f"{path}: malformed PCD: no DATA line in the header")
    missing = [k for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "POINTS") if k not in header]
    if missing:
        raise ValueError(f"{path}: malformed PCD: the header lacks {missing}")

    def integers(key, default=None):
        values = header.get(key, default)
        if not values or not all(v.isascii() and v.isdigit() for v in values):
            raise ValueError(f"{path}: malformed PCD: {key} must be non-negative integers, got {values}")
        return [int(v) for v in values]

    width, height, points = integers("WIDTH")[0], integers("HEIGHT", ["1"])[0], integers("POINTS")[0]
    sizes = integers("SIZE")
    counts = integers("COUNT", ["1"] * len(header["FIELDS"]))
    if not len(header["FIELDS"]) == len(sizes) == len(header["TYPE"]) == len(counts):
        raise ValueError(f"{path}: malformed PCD: FIELDS, SIZE, TYPE and COUNT differ in length")
    if points != width * height:
        raise ValueError(f"{path}: malformed PCD: POINTS {points} != WIDTH {width} x HEIGHT {height}")
    _too_many_points(path, points)
    row_bytes = sum(size * count for size, count in zip(sizes, counts))
    if not 0 < row_bytes <= MAX_PCD_ROW_BYTES:
        raise ValueError(f"{path}: malformed PCD: {row_bytes} bytes a point (SIZE x COUNT); expected 1 to 65536")
    data = header["DATA"][0].lower() if header["DATA"] else ""
    held = path.stat().st_size - offset
    declared = points * row_bytes
    if data == "binary":
        if held < declared or held - declared >= row_bytes:
            raise ValueError(
                f"{path}: malformed PCD: the header declares POINTS {points} ({declared} bytes of binary data) "
                f"but the file holds {held} bytes ({held / row_bytes:g} points)"
            )
    elif data in ("binary_compressed", "binaryscompressed"):
        if points and len(block) < 8:
            raise ValueError(f"{path}: malformed PCD: the compressed data block is missing")
        if points:
            compressed, uncompressed = np.frombuffer(block, "<u4").tolist()
            if uncompressed != declared or compressed > held - 8:
                raise ValueError(
                    f"{path}: malformed PCD: the header declares POINTS {points} ({declared} bytes) but the "
                    f"compressed block says {uncompressed} bytes, {compressed} compressed of {held - 8} held"
                )
    elif data == "ascii":
        if held < points * 2 * sum(counts) - 1:
            raise ValueError(
                f"{path}: malformed PCD: the header declares POINTS {points} but the {held} bytes of ASCII data "
                "cannot hold that many"
            )
    else:
        raise ValueError(f"{path}: malformed PCD: DATA must be ascii, binary or binary_compressed, got {data!r}")
    return {"points": points, "data": data, "row_bytes": row_bytes}


def _read_pcd(path: Path) -> np.ndarray:
    try:
        from pypcd4 import PointCloud
    except ImportError:
        raise ValueError(f"{path}: reading PCD needs pypcd4 (pip install 'jaxnav[maps]')") from None
    header = _pcd_header(path)
    try:
        cloud = PointCloud.from_path(path)
    except Exception as error:  # pypcd4 raises assorted types on malformed headers / data
        raise ValueError(f"{path}: malformed PCD: {error!r}") from None
    rows = int(np.size(cloud.pc_data))
    if rows != header["points"]:
        raise ValueError(
            f"{path}: malformed PCD: the header declares POINTS {header['points']} but the data holds {rows}"
        )
    missing = [f for f in ("x", "y", "z") if f not in cloud.fields]
    if missing:
        raise ValueError(f"{path}: PCD lacks fields {missing} (has {list(cloud.fields)})")
    return np.asarray(cloud.numpy(("x", "y", "z")), np.float64).reshape(-1, 3)


def _read_npy(path: Path) -> np.ndarray:
    """``np.load`` once the header's shape is known to fit the file (``np.load`` allocates it first)."""
    with path.open("rb") as file:
        version = np.lib.format.read_magic(file)
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = reader(file)
        held = path.stat().st_size - file.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: .npy holds Python objects ({dtype}); expected numbers")
    values = math.prod(shape)
    _too_many_points(path, values // 3)
    if values * dtype.itemsize > held:
        raise ValueError(
            f"{path}: the .npy header declares shape {shape} ({values * dtype.itemsize} bytes) but the file "
            f"holds {held} bytes"
        )
    return np.load(path, allow_pickle=False)


def _check_ply_header(path: Path, PlyData) -> None:
    """Element counts of a PLY header bounded by the data the file holds (plyfile allocates them first)."""
    try:
        with path.open("rb") as file:
            header = PlyData._parse_header(file)
            held = path.stat().st_size - file.tell()
    except AttributeError:  # another plyfile: it checks for itself
        return
    binary = not header.text
    need = 0
    for element in header.elements:
        if element.name == "vertex":
            _too_many_points(path, element.count)
        row = 0
        for prop in element.properties:
            dtype = getattr(prop, "len_dtype", None) or prop.val_dtype  # a list: its length at least
            row += np.dtype(dtype).itemsize if binary else 2
        need += element.count * row
    if need - (0 if binary else 1) > held:
        counts = ", ".join(f"{e.count} {e.name}" for e in header.elements)
        raise ValueError(
            f"{path}: malformed PLY: the header declares {counts} ({need} bytes at least) but the file holds "
            f"{held} bytes of data"
        )


def _read_ply(path: Path) -> np.ndarray:
    try:
        from plyfile import PlyData
    except ImportError:
        raise ValueError(f"{path}: reading PLY needs plyfile (pip install 'jaxnav[maps]')") from None
    try:
        _check_ply_header(path, PlyData)
        ply = PlyData.read(str(path))
    except ValueError as error:
        if str(error).startswith(str(path)):
            raise
        raise ValueError(f"{path}: malformed PLY: {error!r}") from None
    except Exception as error:  # plyfile raises PlyParseError and others on malformed files
        raise ValueError(f"{path}: malformed PLY: {error!r}") from None
    if "vertex" not in [element.name for element in ply.elements]:
        raise ValueError(f"{path}: PLY has no 'vertex' element")
    vertex = ply["vertex"]
    names = vertex.data.dtype.names or ()
    missing = [f for f in ("x", "y", "z") if f not in names]
    if missing:
        raise ValueError(f"{path}: PLY vertices lack properties {missing} (have {list(names)})")
    return np.stack([np.asarray(vertex[f], np.float64) for f in ("x", "y", "z")], axis=-1)


def check_points(points, source: str = "point cloud") -> np.ndarray:
    """Validate an ``(N, 3)`` cloud: non-empty, finite. Returns it as float64."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{source}: points must have shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ValueError(f"{source}: empty point cloud")
    bad = ~np.all(np.isfinite(points), axis=1)
    if bad.any():
        raise ValueError(f"{source}: {int(bad.sum())} of {len(points)} points have NaN or inf coordinates")
    return points


def estimate_floor_z(z, bin_width: float = 0.02, dense_fraction: float = 0.2) -> float:
    """The floor height: the lowest *dense* horizontal layer of points.

    z is histogrammed in ``bin_width`` bins; the floor is the lowest bin holding at least
    ``dense_fraction`` of the fullest bin's count (so walls, columns, sparse outliers below the
    slab or a denser ceiling do not move it), refined as the median z within one bin of it.
    """
    z = np.asarray(z, np.float64).ravel()
    lo, hi = float(z.min()), float(z.max())
    if hi - lo < bin_width:
        return float(np.median(z))
    counts, edges = np.histogram(z, bins=int(math.ceil((hi - lo) / bin_width)), range=(lo, hi))
    first = int(np.flatnonzero(counts >= dense_fraction * counts.max())[0])
    centre = 0.5 * (edges[first] + edges[first + 1])
    near = z[np.abs(z - centre) <= bin_width]
    return float(np.median(near)) if near.size else centre


def project_point_cloud(
    points,
    *,
    resolution: float = 0.05,
    floor_z: float | None = None,
    min_height: float = 0.08,
    max_height: float = 1.2,
    floor_tolerance: float = 0.04,
    drop_tolerance: float = 0.06,
    min_points: int = 1,
    floor_support_cells: int = 1,
    bounds: tuple[float, float, float, float] | None = None,
    source: str = "point cloud",
) -> GridMap:
    """Project a gravity-aligned point cloud to a 2-D :class:`GridMap` with a height band.

    Heights are ``h = z - floor_z`` (``floor_z`` estimated by :func:`estimate_floor_z` if None).

    * ``|h| <= floor_tolerance``: floor returns; they mark the cell as supported floor.
    * ``min_height <= h <= max_height``: obstacle returns (low obstacles from 8 cm up to the
      robot's height plus margin); a cell with ``>= min_points`` of them is occupied.
    * ``h > max_height``: overhead (beams, ducts the robot fits under), dropped.
    * ``floor_tolerance < h < min_height``: below the lowest obstacle of interest, dropped.
    * ``h < -drop_tolerance``: returns from below the slab (seen through an opening): occupied.
    * A cell of the scanned region with no floor return within ``floor_support_cells`` cells
      (a hole, a drop-off or an unscanned patch; dilation tolerates sparse floor sampling) is
      occupied: missing floor is an obstacle.

    The scanned region is the xy bounding box of the cloud, or ``bounds = (x_min, x_max, y_min,
    y_max)``; points outside ``bounds`` are ignored. ``info`` reports the floor height and how many
    cells each rule marked.
    """
    points = check_points(points, source)
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"{source}: resolution must be positive, got {resolution}")
    if not 0 <= min_height < max_height:
        raise ValueError(f"{source}: need 0 <= min_height < max_height, got {min_height}, {max_height}")
    if floor_tolerance >= min_height:
        raise ValueError(f"{source}: floor_tolerance ({floor_tolerance}) must be below min_height ({min_height})")
    floor = estimate_floor_z(points[:, 2]) if floor_z is None else float(floor_z)
    if not math.isfinite(floor):
        raise ValueError(f"{source}: floor_z must be finite, got {floor_z}")
    if bounds is None:
        x_min, y_min = points[:, :2].min(axis=0)
        x_max, y_max = points[:, :2].max(axis=0)
    else:
        x_min, x_max, y_min, y_max = (float(b) for b in bounds)
        if not (x_max > x_min and y_max > y_min):
            raise ValueError(f"{source}: bounds must be (x_min, x_max, y_min, y_max) with max > min, got {bounds}")
    origin = (math.floor(x_min / resolution) * resolution, math.floor(y_min / resolution) * resolution)
    cols = int(math.floor((x_max - origin[0]) / resolution)) + 1
    rows = int(math.floor((y_max - origin[1]) / resolution)) + 1
    if rows * cols > MAX_MAP_CELLS:
        raise ValueError(f"{source}: a {rows} x {cols} grid at {resolution} m is too large; use a coarser resolution")
    col = np.floor((points[:, 0] - origin[0]) / resolution).astype(np.int64)
    row = np.floor((points[:, 1] - origin[1]) / resolution).astype(np.int64)
    keep = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    if not keep.any():
        raise ValueError(f"{source}: no points inside the bounds {bounds}")
    flat = (row * cols + col)[keep]
    h = points[keep, 2] - floor

    def cell_counts(selected):
        return np.bincount(flat[selected], minlength=rows * cols).reshape(rows, cols)

    obstacle = cell_counts((h >= min_height) & (h <= max_height)) >= max(int(min_points), 1)
    below = cell_counts(h < -drop_tolerance) > 0
    supported = cell_counts(np.abs(h) <= floor_tolerance) > 0
    if floor_support_cells > 0:
        from scipy import ndimage

        supported = ndimage.binary_dilation(supported, iterations=int(floor_support_cells))
    missing_floor = ~supported
    occupied = obstacle | below | missing_floor
    info = {
        "floor_z": floor,
        "floor_z_estimated": floor_z is None,
        "points": int(len(points)),
        "obstacle_cells": int(obstacle.sum()),
        "below_floor_cells": int((below & ~obstacle).sum()),
        "missing_floor_cells": int((missing_floor & ~obstacle & ~below).sum()),
        "height_band": [min_height, max_height],
    }
    return GridMap(occupied, np.zeros_like(occupied), resolution, origin, source, info)


def import_map(path, **projection) -> GridMap:
    """Import a ROS map (``.yaml``) or a point cloud (``.pcd``, ``.ply``, ``.npy``, ``.xyz``).

    ``projection`` keyword arguments go to :func:`project_point_cloud` (ignored for ROS maps).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in ROS_MAP_SUFFIXES:
        return read_ros_map(path)
    if suffix in POINT_CLOUD_SUFFIXES:
        return project_point_cloud(read_point_cloud(path), source=str(path), **projection)
    raise ValueError(
        f"{path}: unknown map format {suffix!r}: expected a ROS map .yaml or a point cloud {POINT_CLOUD_SUFFIXES}"
    )


def example_map_path() -> Path:
    """The shipped example site map (``configs/maps/site_example.yaml``)."""
    return Path(str(resources.files("configs") / "maps" / "site_example.yaml"))


# ---------------------------------------------------------------------------------------------
# Reachability on grids (JAX).


def traversable(occupied: Array, resolution, robot_radius) -> Array:
    """Cells ``(H, W)`` where a disc of ``robot_radius`` centred on the cell centre is clear.

    Clear means the occupancy grid's own field says so (:mod:`jaxnav.occupancy`): the distance to
    the nearest occupied cell centre, minus half a cell, exceeds the radius, i.e.
    ``grid_disc_clearance(grid, centre, robot_radius) > 0`` at the centre. One exact distance
    transform.
    """
    resolution = jnp.asarray(resolution, jnp.float32)
    return distance_transform(occupied, resolution) - 0.5 * resolution > robot_radius


def _spread(reach: Array, free: Array, axis: int) -> Array:
    """Spread ``reach`` along every maximal run of ``free`` cells on ``axis`` (both directions)."""
    n = free.shape[axis]
    index = lax.broadcasted_iota(jnp.int32, free.shape, axis)
    source = reach & free
    last_block = lax.cummax(jnp.where(free, -1, index), axis=axis)
    last_source = lax.cummax(jnp.where(source, index, -1), axis=axis)
    next_block = lax.cummin(jnp.where(free, n, index), axis=axis, reverse=True)
    next_source = lax.cummin(jnp.where(source, index, n), axis=axis, reverse=True)
    return free & ((last_source > last_block) | (next_source < next_block))


def flood_fill(free: Array, seeds: Array, max_iters: int | None = None) -> Array:
    """The 4-connected component(s) of ``free`` containing ``seeds`` (both boolean ``(H, W)``).

    ``lax.while_loop`` until nothing changes. Each iteration is the fixed point of the
    4-neighbour dilation masked by free space along rows, then along columns (computed in one
    pass with cumulative max / min, so a straight corridor costs one iteration instead of its
    length): the result is exactly the set that repeated masked 4-neighbour dilation converges to,
    in as many iterations as the paths have turns. ``max_iters`` (default ``H * W``) only bounds the
    loop for safety. Jittable and vmappable.
    """
    free = jnp.asarray(free, bool)
    reach = jnp.asarray(seeds, bool) & free
    limit = free.size if max_iters is None else int(max_iters)

    def body(state):
        reach, _, i = state
        new = _spread(_spread(reach, free, 1), free, 0)
        return new, jnp.any(new != reach), i + 1

    reach, _, _ = lax.while_loop(lambda s: s[1] & (s[2] < limit), body, (reach, jnp.any(reach), 0))
    return reach


def point_cell(point: Array, origin: Array, resolution, shape: tuple[int, int]) -> tuple[Array, Array, Array]:
    """``(row, col, inside)`` of the cell containing world ``point``; indices clipped into the grid."""
    rel = (jnp.asarray(point, jnp.float32) - jnp.asarray(origin, jnp.float32)) / jnp.asarray(resolution, jnp.float32)
    col = jnp.floor(rel[..., 0]).astype(jnp.int32)
    row = jnp.floor(rel[..., 1]).astype(jnp.int32)
    inside = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
    return jnp.clip(row, 0, shape[0] - 1), jnp.clip(col, 0, shape[1] - 1), inside


def reachable_points(
    occupied: Array, resolution, origin, start: Array, goals: Array, robot_radius
) -> tuple[Array, Array]:
    """Whether a disc robot of ``robot_radius`` can drive from ``start`` (2,) to each of ``goals``.

    Returns ``(start_ok (), goal_reachable (G,))``: ``start_ok`` says the start cell is inside the
    grid and traversable; a goal is reachable when its cell is in the start's 4-connected
    traversable component. Jittable and vmappable (``occupied``'s shape is static).
    """
    occupied = jnp.asarray(occupied, bool)
    free = traversable(occupied, resolution, robot_radius)
    row, col, inside = point_cell(start, origin, resolution, occupied.shape)
    start_ok = inside & free[row, col]
    seeds = jnp.zeros_like(free).at[row, col].set(start_ok)
    reach = flood_fill(free, seeds)
    g_row, g_col, g_inside = point_cell(goals, origin, resolution, occupied.shape)
    return start_ok, g_inside & reach[g_row, g_col]


def grid_map_reachable(grid, start, goals, robot_radius: float = 0.6) -> tuple[bool, np.ndarray]:
    """Host convenience: :func:`reachable_points` on a :class:`GridMap` / OccupancyGrid (unknown blocks)."""
    grid = _as_grid_map(grid)
    start_ok, reach = _reachable_points_jit(
        grid.blocked,
        np.float32(grid.resolution),
        np.asarray(grid.origin, np.float32),
        np.asarray(start, np.float32),
        np.asarray(goals, np.float32).reshape(-1, 2),
        np.float32(robot_radius),
    )
    return bool(start_ok), np.asarray(reach)


_reachable_points_jit = jax.jit(reachable_points)
