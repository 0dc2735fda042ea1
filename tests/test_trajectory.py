"""Trajectory CSV import: parsing, lat/lon -> local metres, resampling, picking, and fuzzing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from annotator.formats.trajectory import (
    WGS84_A,
    WGS84_E2,
    Trajectory,
    TrajectoryFileError,
    latlon_to_local_metres,
    parse_trajectory_csv,
)
from annotator.odometry.resample import nearest_frame, resample_to_frames, trajectory_gaps

N = 100
RANGE = "an integer frame 0..99 (the video has 100 frames, numbered from 0)"


def pt(data: bytes | str, *, n_frames: int = N) -> Trajectory:
    return parse_trajectory_csv(data, source="t.csv", n_frames=n_frames)


def problems(data: bytes | str, **kw) -> list[str]:
    with pytest.raises(TrajectoryFileError) as e:
        pt(data, **kw)
    return [str(p) for p in e.value.problems]


def _ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(lat) ** 2)
    return np.array([n * math.cos(lat) * math.cos(lon), n * math.cos(lat) * math.sin(lon), n * (1 - WGS84_E2) * math.sin(lat)])


# --- parsing ------------------------------------------------------------------------------------


def test_xy_file_is_parsed_and_sorted_by_frame():
    traj = pt("frame,x,y\n0,0,0\n10,10,-5\n5,2.5,1e1\n")
    assert traj.source_kind == "xy" and traj.origin_latlon is None
    assert traj.frames.tolist() == [0, 5, 10] and traj.frames.dtype == np.int64
    assert traj.xy.tolist() == [[0.0, 0.0], [2.5, 10.0], [10.0, -5.0]]


def test_columns_may_come_in_any_order_with_any_case_bom_crlf_and_blank_lines():
    traj = pt(b"\xef\xbb\xbfY, Frame ,X\r\n\r\n3,1,7\r\n")
    assert traj.frames.tolist() == [1] and traj.xy.tolist() == [[7.0, 3.0]]
    ll = pt("lon,lat,frame\n7,45,2\n")
    assert ll.source_kind == "latlon" and ll.origin_latlon == (45.0, 7.0)


def test_latlon_origin_is_the_lowest_frame_and_maps_to_zero():
    traj = pt("frame,lat,lon\n5,45.001,7\n2,45,7\n9,45,7.001\n")
    assert traj.origin_latlon == (45.0, 7.0)
    assert traj.frames.tolist() == [2, 5, 9]
    assert traj.xy[0].tolist() == [0.0, 0.0]
    assert traj.xy[1] == pytest.approx([0.0, 111.1318], abs=1e-3)
    assert traj.xy[2] == pytest.approx([78.8468, 0.0005], abs=1e-3)


# --- lat/lon conversion -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "lat0, north_m, east_m",
    # metres per 0.001 degree on WGS84: 110.574 / 111.319 at the equator, 111.132 / 78.847 at 45°,
    # 111.412 / 55.800 at 60° (the standard table of degree lengths)
    [(0.0, 110.574, 111.319), (45.0, 111.132, 78.847), (60.0, 111.412, 55.800)],
)
def test_one_thousandth_of_a_degree_matches_the_wgs84_degree_lengths(lat0, north_m, east_m):
    xy = latlon_to_local_metres(np.array([lat0 + 0.001, lat0]), np.array([10.0, 10.001]), (lat0, 10.0))
    assert xy[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert xy[0, 1] == pytest.approx(north_m, abs=1e-3)
    assert xy[1, 0] == pytest.approx(east_m, abs=1e-3)
    assert abs(xy[1, 1]) < 1e-3  # a parallel bends away from the tangent plane's east axis


def test_ten_km_along_the_equator_and_a_meridian_within_1e_6():
    # Equator: a geodesic, length a * dlon exactly.
    dlon = math.degrees(10_000 / WGS84_A)
    east = latlon_to_local_metres(np.array([0.0]), np.array([dlon]), (0.0, 0.0))[0, 0]
    assert abs(east / 10_000 - 1) < 1e-6
    # Meridian from 60°N: arc length is the integral of the meridional radius M(phi).
    phi = np.linspace(math.radians(60), math.radians(60.09), 10_001)
    m = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * np.sin(phi) ** 2) ** 1.5
    arc = float(np.sum((m[1:] + m[:-1]) / 2 * np.diff(phi)))
    north = latlon_to_local_metres(np.array([60.09]), np.array([5.0]), (60.0, 5.0))[0, 1]
    assert 9_990 < arc < 10_030
    assert abs(north / arc - 1) < 1e-6


@pytest.mark.parametrize("lat0", [0.0, 45.0, 60.0, 80.0, -33.0])
def test_distances_within_10_km_match_the_ellipsoid_to_1e_5(lat0):
    # Points up to ~10 km from the origin in many directions; reference: straight-line (ECEF)
    # distance, which differs from the geodesic by < 1e-7 at this range.
    lon0 = 120.0
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    dlat = 9_000 * np.cos(ang) / 111_000
    dlon = 9_000 * np.sin(ang) / (111_000 * math.cos(math.radians(lat0)))
    lats, lons = lat0 + dlat, lon0 + dlon
    xy = latlon_to_local_metres(lats, lons, (lat0, lon0))
    for i in range(len(ang)):
        for j in range(i + 1, len(ang)):
            ref = np.linalg.norm(_ecef(lats[i], lons[i]) - _ecef(lats[j], lons[j]))
            assert abs(np.linalg.norm(xy[i] - xy[j]) / ref - 1) < 1e-5


def test_conversion_crosses_the_antimeridian():
    xy = latlon_to_local_metres(np.array([0.0]), np.array([-179.9995]), (0.0, 179.9995))
    assert xy[0] == pytest.approx([111.319, 0.0], abs=1e-3)


# --- errors -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "row, message",
    [
        ("1.5,0,0", f"frame: found 1.5, not a whole number; expected {RANGE}"),
        ("-1,0,0", f"frame: found -1, a negative frame; expected {RANGE}"),
        ("100,0,0", f"frame: found 100, past the end of the video; expected {RANGE}"),
        ("x,0,0", f"frame: found 'x', not a number; expected {RANGE}"),
        ("3,nan,0", "x: found 'nan', not a number; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,0,inf", "y: found 'inf', not a number; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,1e999,0", "x: found '1e999'; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,2e8,0", "x: found '2e8'; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,0," + "9" * 400, f"y: found '{'9' * 37}...'; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,0,", "y: found '', not a number; expected a number of metres in [-1e+08, 1e+08]"),
        ("3,0", "found 2 columns; expected 3 (frame,x,y)"),
    ],
)
def test_xy_row_errors_name_line_found_and_expected(row, message):
    assert problems(f"frame,x,y\n0,0,0\n\n{row}\n") == [f"t.csv: line 4: {message}"]


@pytest.mark.parametrize(
    "row, message",
    [
        ("3,90.5,0", "lat: found '90.5'; expected a number of degrees in [-90, 90]"),
        ("3,0,-180.01", "lon: found '-180.01'; expected a number of degrees in [-180, 180]"),
        ("3,north,0", "lat: found 'north', not a number; expected a number of degrees in [-90, 90]"),
    ],
)
def test_latlon_range_errors(row, message):
    assert problems(f"frame,lat,lon\n0,0,0\n{row}\n") == [f"t.csv: line 3: {message}"]


def test_all_row_problems_are_collected_including_duplicates():
    assert problems("frame,x,y\n4,0,0\n4,1,1\n200,abc,0\n") == [
        "t.csv: line 3: frame 4 already has a point on line 2; expected each frame at most once",
        f"t.csv: line 4: frame: found 200, past the end of the video; expected {RANGE}",
        "t.csv: line 4: x: found 'abc', not a number; expected a number of metres in [-1e+08, 1e+08]",
    ]


@pytest.mark.parametrize(
    "text, message",
    [
        ("frame,x,z\n0,0,0\n", "line 1: found header 'frame,x,z'; expected the header frame,x,y (metres) or frame,lat,lon (degrees)"),
        ("frame,lat,y\n", "line 1: found header 'frame,lat,y'; expected the header frame,x,y (metres) or frame,lat,lon (degrees)"),
        ("frame;x;y\n", "line 1: found header 'frame;x;y'; expected the header frame,x,y (metres) or frame,lat,lon (degrees) (the file must be comma-separated)"),
        ("frame,lat,lon,alt\n", "line 1: found header 'frame,lat,lon,alt'; expected the header frame,x,y (metres) or frame,lat,lon (degrees)"),
        ("0,1,2\n", "line 1: found header '0,1,2'; expected the header frame,x,y (metres) or frame,lat,lon (degrees)"),
        ("", "the file is empty; expected the header frame,x,y (metres) or frame,lat,lon (degrees) and one point per line"),
        ("frame,x,y\n\n", "the file has a header but no points; expected at least one point"),
        (b"frame,x,y\n0,\xff,0\n", "line 2: the byte at offset 12 (0xff) is not valid UTF-8; expected UTF-8 text (re-save the file as UTF-8)"),
        ('frame,x,y\n0,"1"2,3\n', "line 2: malformed CSV (',' expected after '\"'); the rest of the file was not read"),
    ],
)
def test_file_level_errors(text, message):
    assert problems(text) == [f"t.csv: {message}"]


def test_error_type_and_caller_errors():
    with pytest.raises(ValueError) as e:
        pt("frame,x,y\n-5,0,0\n")
    assert isinstance(e.value, TrajectoryFileError)
    assert str(e.value).splitlines()[0] == "trajectory file 't.csv' has 1 problem:"
    with pytest.raises(ValueError, match="n_frames must be >= 0, got -2"):
        pt("frame,x,y\n0,0,0\n", n_frames=-2)


# --- resampling, gaps, picking --------------------------------------------------------------------


def _traj() -> Trajectory:
    return Trajectory(np.array([2, 4, 7]), np.array([[0.0, 0.0], [2.0, 4.0], [8.0, 1.0]]), "xy")


def test_resample_interpolates_gaps_and_leaves_outside_nan():
    out = resample_to_frames(_traj(), 10)
    assert out.shape == (10, 2)
    assert np.isnan(out[[0, 1, 8, 9]]).all()
    np.testing.assert_allclose(out[2:8], [[0, 0], [1, 2], [2, 4], [4, 3], [6, 2], [8, 1]], rtol=0, atol=1e-12)


def test_resample_clips_to_the_video_and_handles_samples_past_its_end():
    out = resample_to_frames(_traj(), 5)
    assert np.isnan(out[:2]).all()
    np.testing.assert_allclose(out[2:], [[0, 0], [1, 2], [2, 4]], rtol=0, atol=1e-12)
    late = Trajectory(np.array([6, 8]), np.zeros((2, 2)), "xy")
    assert np.isnan(resample_to_frames(late, 5)).all()
    assert resample_to_frames(_traj(), 0).shape == (0, 2)


def test_gaps_list_missing_runs():
    assert trajectory_gaps(_traj()) == [(3, 3), (5, 6)]
    assert trajectory_gaps(Trajectory(np.array([1, 2, 3]), np.zeros((3, 2)), "xy")) == []
    assert trajectory_gaps(pt("frame,x,y\n9,0,0\n0,1,1\n")) == [(1, 8)]


def test_nearest_frame_skips_nan_and_breaks_ties_low():
    per_frame = resample_to_frames(_traj(), 10)
    assert nearest_frame(per_frame, (0.0, 0.0)) == 2
    assert nearest_frame(per_frame, (4.2, 2.9)) == 5
    assert nearest_frame(per_frame, (100.0, 1.0)) == 7
    assert nearest_frame(np.array([[1.0, 0.0], [-1.0, 0.0]]), [0.0, 0.0]) == 0


def test_nearest_frame_rejects_bad_input():
    with pytest.raises(ValueError, match=r"traj_xy: no finite position to pick from"):
        nearest_frame(np.full((3, 2), np.nan), (0, 0))
    with pytest.raises(ValueError, match=r"traj_xy: expected shape \(N, 2\), got \(3,\)"):
        nearest_frame(np.zeros(3), (0, 0))
    with pytest.raises(ValueError, match=r"point_xy: expected two finite numbers"):
        nearest_frame(np.zeros((3, 2)), (0, float("nan")))


# --- properties ---------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _parse_or_file_error(data: bytes | str) -> None:
    try:
        traj = pt(data)
    except TrajectoryFileError as e:
        assert e.problems and all(p.source == "t.csv" for p in e.problems)
        return
    assert np.all(np.diff(traj.frames) > 0) and traj.frames.min() >= 0 and traj.frames.max() < N
    assert np.isfinite(traj.xy).all() and traj.xy.shape == (len(traj.frames), 2)


@FUZZ
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_trajectory_file_error(data):
    _parse_or_file_error(data)


@FUZZ
@given(st.sampled_from(["frame,x,y\n", "frame,lat,lon\n", "lat,frame,lon\n"]), st.text(alphabet=',"\n\r \t.-+eE0123456789na;', max_size=80))
def test_random_csv_text_only_ever_raises_trajectory_file_error(header, text):
    _parse_or_file_error(header + text)


@FUZZ
@given(st.dictionaries(st.integers(0, N - 1), st.tuples(st.floats(-89.9, 89.9), st.floats(-179.9, 179.9)), min_size=1, max_size=10))
def test_latlon_origin_point_is_always_zero_and_resample_hits_every_sample(points):
    text = "frame,lat,lon\n" + "".join(f"{f},{lat!r},{lon!r}\n" for f, (lat, lon) in points.items())
    traj = pt(text)
    assert traj.xy[0].tolist() == [0.0, 0.0]
    per_frame = resample_to_frames(traj, N)
    np.testing.assert_array_equal(per_frame[traj.frames], traj.xy)
