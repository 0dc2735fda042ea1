"""Vehicle trajectories imported from CSV, for the map view: per-frame positions in local metres.

Accepted files (header required, comma-separated, validated like anchor files; see
``problems`` for encoding, blank-line and number rules):

- ``frame,x,y``: positions already in metres (any local or projected frame, e.g. UTM).
- ``frame,lat,lon``: WGS84 degrees, converted to metres east (x) / north (y) of the point with the
  lowest frame. The conversion goes through Earth-centred coordinates on the WGS84 ellipsoid and
  the exact east/north/up frame at that origin, dropping "up" (a local tangent plane, "ENU").
  Distances in that plane differ from distances on the ellipsoid only by the plane's
  foreshortening: about 1e-6 relative within 10 km of the origin (8.9e-7 measured against ECEF
  chords at latitudes 0-80°), far inside the 0.1 % the map needs. A plain equirectangular
  projection with cos(origin latitude) scales east-west distances 10 km north of a 45°N origin
  by 0.157 % too much, which is why it is not used.

Decisions: the three columns may come in any order but must be exactly one of the two sets;
rows need not be sorted (they come back sorted by frame); a frame may appear only once; NaN,
inf, non-numbers, |x| or |y| over 1e8 m (100,000 km: not metres) and latitude/longitude out
of [-90, 90] / [-180, 180] are errors. Missing frames are allowed and kept missing in the
Trajectory (``odometry.resample.trajectory_gaps`` lists them for the UI; ``resample_to_frames`` interpolates
linearly across gaps for display and leaves frames before the first / after the last sample NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .problems import (
    FileProblem,
    InterchangeFileError,
    decode_text,
    frame_from_cell,
    parse_number_cell,
    read_csv_rows,
)

# WGS84 ellipsoid
WGS84_A = 6378137.0  # semi-major axis, metres
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)  # first eccentricity squared

MAX_ABS_METRES = 1e8
_XY_COLUMNS = ("frame", "x", "y")
_LATLON_COLUMNS = ("frame", "lat", "lon")


class TrajectoryFileError(InterchangeFileError):
    """A trajectory CSV failed validation; ``.problems`` lists every problem."""

    what = "trajectory file"


@dataclass(frozen=True, eq=False)  # eq=False: numpy arrays do not compare to a single bool
class Trajectory:
    """Positions at some frames: ``frames`` (M,) int64 strictly increasing, ``xy`` (M, 2) metres.

    ``xy`` is (east, north) for lat/lon files; ``origin_latlon`` is then the (lat, lon) in degrees
    of the point with the lowest frame, i.e. xy (0, 0).
    """

    frames: np.ndarray
    xy: np.ndarray
    source_kind: str  # 'xy' | 'latlon'
    origin_latlon: tuple[float, float] | None = None


def latlon_to_local_metres(lat_deg: np.ndarray, lon_deg: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """(N, 2) metres east/north of ``origin`` (lat, lon degrees) in its WGS84 tangent plane.

    Exact ECEF -> ENU rotation on the ellipsoid at height 0, "up" dropped; see the module docstring
    for the accuracy.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])

    def ecef(phi: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(phi) ** 2)  # prime-vertical radius
        return n * np.cos(phi) * np.cos(lam), n * np.cos(phi) * np.sin(lam), n * (1 - WGS84_E2) * np.sin(phi)

    x, y, z = ecef(lat, lon)
    x0, y0, z0 = ecef(np.float64(lat0), np.float64(lon0))
    dx, dy, dz = x - x0, y - y0, z - z0
    east = -math.sin(lon0) * dx + math.cos(lon0) * dy
    north = -math.sin(lat0) * math.cos(lon0) * dx - math.sin(lat0) * math.sin(lon0) * dy + math.cos(lat0) * dz
    return np.stack([east, north], axis=-1)


def _header_columns(cells: Sequence[str]) -> tuple[str, dict[str, int]] | None:
    """(kind, column index by name) for a valid header, else None."""
    names = [c.lower() for c in cells]
    for kind, columns in (("xy", _XY_COLUMNS), ("latlon", _LATLON_COLUMNS)):
        if len(names) == 3 and sorted(names) == sorted(columns):
            return kind, {name: names.index(name) for name in columns}
    return None


def _coordinate(cell: str, name: str, low: float, high: float, unit: str) -> float:
    """A finite number in [low, high], or ValueError naming the column, what was found and expected."""
    expected = f"a number of {unit} in [{low:g}, {high:g}]"
    try:
        value = float(parse_number_cell(cell))
    except ValueError as e:
        raise ValueError(f"{name}: {e}; expected {expected}") from None
    except OverflowError:  # a 4000-digit integer does not fit a float
        value = math.inf
    if not math.isfinite(value) or not low <= value <= high:
        shown = cell if len(cell) <= 40 else cell[:37] + "..."
        raise ValueError(f"{name}: found {shown!r}; expected {expected}")
    return value


def parse_trajectory_csv(data: bytes | str, *, source: str, n_frames: int) -> Trajectory:
    """Validate a ``frame,x,y`` or ``frame,lat,lon`` CSV for a video of ``n_frames`` frames.

    Returns the Trajectory (sorted by frame, lat/lon converted to local metres) or raises
    TrajectoryFileError listing every problem with its 1-based line (the header is line 1).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    expected_header = "the header frame,x,y (metres) or frame,lat,lon (degrees)"
    text, problems = decode_text(data, source=source)
    if problems:
        raise TrajectoryFileError(problems)
    if not text.strip():
        message = f"the file is empty; expected {expected_header} and one point per line"
        raise TrajectoryFileError([FileProblem(source, "", message)])
    rows, csv_problems = read_csv_rows(text, source=source)
    if not rows:
        message = f"the file has no non-blank line; expected {expected_header}"
        raise TrajectoryFileError(csv_problems or [FileProblem(source, "", message)])
    header, body = rows[0], rows[1:]
    parsed_header = _header_columns(header.cells)
    if parsed_header is None:
        found = ",".join(header.cells)
        hint = " (the file must be comma-separated)" if ";" in found or "\t" in found else ""
        message = f"found header {found[:60]!r}; expected {expected_header}{hint}"
        raise TrajectoryFileError([FileProblem(source, f"line {header.line}", message), *csv_problems])
    kind, column = parsed_header
    if kind == "xy":
        limits = {"x": (-MAX_ABS_METRES, MAX_ABS_METRES, "metres"), "y": (-MAX_ABS_METRES, MAX_ABS_METRES, "metres")}
        value_names = ("x", "y")
    else:
        limits = {"lat": (-90.0, 90.0, "degrees"), "lon": (-180.0, 180.0, "degrees")}
        value_names = ("lat", "lon")

    frames: list[int] = []
    values: list[tuple[float, float]] = []
    first_line: dict[int, int] = {}
    for row in body:
        where = f"line {row.line}"
        if len(row.cells) != 3:
            message = f"found {len(row.cells)} columns; expected 3 ({','.join(header.cells)})"
            problems.append(FileProblem(source, where, message))
            continue
        frame: int | None = None
        try:
            frame = frame_from_cell(row.cells[column["frame"]], n_frames)
        except ValueError as e:
            problems.append(FileProblem(source, where, f"frame: {e}"))
        point: list[float] = []
        for name in value_names:
            low, high, unit = limits[name]
            try:
                point.append(_coordinate(row.cells[column[name]], name, low, high, unit))
            except ValueError as e:
                problems.append(FileProblem(source, where, str(e)))
        if frame is not None and frame in first_line:
            message = f"frame {frame} already has a point on line {first_line[frame]}"
            problems.append(FileProblem(source, where, f"{message}; expected each frame at most once"))
            continue
        if frame is not None:
            first_line[frame] = row.line
        if frame is not None and len(point) == 2:
            frames.append(frame)
            values.append((point[0], point[1]))
    problems += csv_problems
    if not problems and not frames:
        problems.append(FileProblem(source, "", "the file has a header but no points; expected at least one point"))
    if problems:
        raise TrajectoryFileError(problems)

    order = np.argsort(np.asarray(frames, dtype=np.int64), kind="stable")
    frames_arr = np.asarray(frames, dtype=np.int64)[order]
    vals = np.asarray(values, dtype=np.float64)[order]
    if kind == "xy":
        return Trajectory(frames_arr, vals, "xy")
    origin = (float(vals[0, 0]), float(vals[0, 1]))
    return Trajectory(frames_arr, latlon_to_local_metres(vals[:, 0], vals[:, 1], origin), "latlon", origin)


