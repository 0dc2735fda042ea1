"""Zone styles of the synthetic campus: colours, textures, lighting and roadside furniture.

Like the paper's campus (teaching zone A, residential zone B, landscape zone C and the second visit
of the teaching area, D), each zone has its own look. The look is deliberately independent of the
scene category: every zone contains straight road, turns and alerting traffic, so colours and
textures tell a classifier where the car is, never what the scene means.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class ZoneStyle:
    """Everything that makes one campus zone look different from another (colours are RGB)."""

    key: str
    name: str
    # sky and light
    sky_top: RGB
    sky_horizon: RGB
    haze: RGB
    light_gain: tuple[float, float, float]  # colour temperature applied to the whole frame
    cloudiness: float  # 0..1, amount of cloud blobs in the sky panorama
    skyline: str  # "city" | "hills" | "trees": silhouettes at the horizon
    skyline_color: RGB
    sun_side: int  # +1: sun on the right (shadows fall to the left), -1: on the left
    shade_strength: float  # ground brightness under tree/building shadow (0 black .. 1 none)
    # road cross-section
    half_width: tuple[float, float]  # carriageway half width range, metres
    asphalt: RGB
    asphalt_noise: float  # relative brightness noise of the road surface
    patch_rate: float  # repaired-asphalt patches per 100 m
    strip_color: RGB  # parking / bike strip paving
    strip_prob: float  # chance that a side of a section has a strip
    kerb_colors: tuple[RGB, RGB]  # alternating kerb stones
    sidewalk: RGB
    sidewalk_width: tuple[float, float]
    verge: RGB  # ground between sidewalk and buildings (grass, dirt, plaza)
    lane_mark: RGB
    centre_line: tuple[float, float, float]  # probabilities of dashed, solid, none
    edge_lines: bool
    # roadside
    side_types: tuple[tuple[str, float], ...]  # section types ("building", "trees", "open", "hedge", "lake", "wall") with weights
    building_height: tuple[float, float]
    building_setback: tuple[float, float]
    building_depth: tuple[float, float]
    facade_colors: tuple[RGB, ...]
    window_colors: tuple[RGB, ...]
    floor_height: float
    bay_width: float
    window_fill: tuple[float, float]  # window width, height as fractions of bay and floor
    pitched_roofs: bool
    roof_color: RGB
    wall_color: RGB
    tree_rate: float  # trees per 100 m per side in "trees" sections (others get a quarter)
    canopy_colors: tuple[RGB, ...]
    trunk_color: RGB
    canopy_radius: tuple[float, float]
    pine_share: float
    pole_spacing: float  # metres between street lamps on the right side (0: none)
    pole_color: RGB
    parked_rate: float  # parked cars per 100 m of strip
    pedestrian_rate: float  # sidewalk pedestrians per 100 m (both sides)
    cyclist_rate: float  # bike-strip cyclists per 100 m


TEACHING = ZoneStyle(
    key="A", name="teaching and research",
    sky_top=(96, 140, 205), sky_horizon=(196, 214, 232), haze=(188, 200, 212),
    light_gain=(0.96, 1.0, 1.07), cloudiness=0.35, skyline="city", skyline_color=(150, 160, 176),
    sun_side=1, shade_strength=0.55,
    half_width=(3.4, 4.2), asphalt=(78, 80, 84), asphalt_noise=0.07, patch_rate=1.5,
    strip_color=(120, 112, 104), strip_prob=0.55,
    kerb_colors=((190, 190, 186), (150, 150, 146)), sidewalk=(168, 160, 150), sidewalk_width=(2.5, 4.0),
    verge=(128, 124, 116), lane_mark=(232, 232, 226), centre_line=(0.7, 0.3, 0.0), edge_lines=True,
    side_types=(("building", 0.5), ("trees", 0.25), ("open", 0.1), ("hedge", 0.15)),
    building_height=(12.0, 26.0), building_setback=(3.0, 9.0), building_depth=(12.0, 25.0),
    facade_colors=((186, 180, 168), (160, 84, 70), (205, 198, 182), (132, 136, 140), (176, 150, 120)),
    window_colors=((54, 70, 88), (90, 110, 128), (40, 46, 56)),
    floor_height=3.8, bay_width=3.4, window_fill=(0.62, 0.5), pitched_roofs=False, roof_color=(90, 90, 96),
    wall_color=(150, 146, 140),
    tree_rate=9.0, canopy_colors=((112, 150, 60), (150, 170, 70), (90, 130, 62)), trunk_color=(84, 66, 52),
    canopy_radius=(1.6, 2.8), pine_share=0.1,
    pole_spacing=28.0, pole_color=(70, 74, 80),
    parked_rate=7.0, pedestrian_rate=9.0, cyclist_rate=2.5,
)

RESIDENTIAL = ZoneStyle(
    key="B", name="residential",
    sky_top=(120, 150, 196), sky_horizon=(226, 212, 190), haze=(214, 204, 186),
    light_gain=(1.09, 1.0, 0.88), cloudiness=0.55, skyline="city", skyline_color=(176, 164, 150),
    sun_side=-1, shade_strength=0.6,
    half_width=(2.8, 3.3), asphalt=(98, 94, 90), asphalt_noise=0.1, patch_rate=4.0,
    strip_color=(140, 126, 110), strip_prob=0.75,
    kerb_colors=((176, 172, 164), (176, 172, 164)), sidewalk=(150, 138, 124), sidewalk_width=(1.8, 2.6),
    verge=(120, 112, 96), lane_mark=(226, 196, 90), centre_line=(0.3, 0.2, 0.5), edge_lines=False,
    side_types=(("building", 0.65), ("trees", 0.15), ("wall", 0.2)),
    building_height=(9.0, 18.0), building_setback=(2.0, 5.0), building_depth=(10.0, 14.0),
    facade_colors=((226, 208, 176), (214, 170, 160), (176, 196, 206), (230, 224, 210), (196, 170, 130)),
    window_colors=((70, 64, 60), (110, 100, 88), (60, 70, 84)),
    floor_height=3.0, bay_width=2.6, window_fill=(0.5, 0.55), pitched_roofs=True, roof_color=(130, 70, 56),
    wall_color=(170, 120, 96),
    tree_rate=7.0, canopy_colors=((84, 120, 56), (104, 132, 52)), trunk_color=(74, 60, 48),
    canopy_radius=(1.4, 2.2), pine_share=0.0,
    pole_spacing=35.0, pole_color=(92, 84, 76),
    parked_rate=13.0, pedestrian_rate=7.0, cyclist_rate=3.0,
)

LANDSCAPE = ZoneStyle(
    key="C", name="landscape",
    sky_top=(110, 160, 200), sky_horizon=(206, 224, 220), haze=(190, 210, 200),
    light_gain=(0.97, 1.05, 0.97), cloudiness=0.7, skyline="hills", skyline_color=(104, 136, 118),
    sun_side=1, shade_strength=0.5,
    half_width=(3.0, 3.5), asphalt=(118, 96, 88), asphalt_noise=0.08, patch_rate=1.0,
    strip_color=(150, 140, 120), strip_prob=0.3,
    kerb_colors=((210, 210, 204), (110, 110, 106)), sidewalk=(180, 168, 140), sidewalk_width=(2.0, 3.0),
    verge=(96, 140, 70), lane_mark=(236, 236, 230), centre_line=(0.5, 0.1, 0.4), edge_lines=False,
    side_types=(("trees", 0.45), ("open", 0.15), ("lake", 0.2), ("hedge", 0.1), ("building", 0.1)),
    building_height=(5.0, 9.0), building_setback=(4.0, 10.0), building_depth=(8.0, 12.0),
    facade_colors=((170, 60, 48), (190, 170, 130), (150, 40, 40)),
    window_colors=((60, 40, 34), (40, 60, 50)),
    floor_height=3.6, bay_width=3.0, window_fill=(0.55, 0.55), pitched_roofs=True, roof_color=(70, 80, 84),
    wall_color=(200, 196, 184),
    tree_rate=14.0, canopy_colors=((60, 110, 50), (80, 130, 60), (120, 150, 70), (50, 96, 60)),
    trunk_color=(70, 56, 44), canopy_radius=(2.0, 3.4), pine_share=0.3,
    pole_spacing=40.0, pole_color=(60, 64, 60),
    parked_rate=3.0, pedestrian_rate=5.0, cyclist_rate=2.0,
)

# Zone D: the teaching area on the second drive. Same style family as A (the paper's part II is
# "the same location with zone A but different routes"), with facades and windows it never showed.
TEACHING_REVISITED = replace(
    TEACHING, key="D", name="teaching and research (revisited)",
    light_gain=(1.0, 1.0, 1.02), sun_side=-1, cloudiness=0.5,
    facade_colors=((196, 188, 170), (150, 96, 80), (120, 128, 136), (214, 206, 196), (168, 140, 112)),
    window_colors=((64, 80, 96), (36, 42, 52), (104, 120, 130)),
    floor_height=3.5, bay_width=3.0, window_fill=(0.7, 0.45),
)

ZONE_STYLES: dict[str, ZoneStyle] = {s.key: s for s in (TEACHING, RESIDENTIAL, LANDSCAPE, TEACHING_REVISITED)}

# Shared by all zones: the city's cars and people.
CAR_COLORS: tuple[RGB, ...] = (
    (200, 200, 204), (30, 32, 36), (160, 30, 34), (40, 70, 140), (220, 220, 216), (110, 114, 120),
    (180, 150, 90), (60, 100, 70), (236, 236, 240), (90, 40, 30),
)
CLOTHES_COLORS: tuple[RGB, ...] = (
    (30, 30, 34), (200, 40, 40), (40, 80, 160), (230, 230, 226), (90, 120, 70), (220, 180, 60),
    (120, 70, 130), (140, 140, 146), (200, 120, 60), (60, 60, 90),
)
SKIN_COLORS: tuple[RGB, ...] = ((230, 190, 160), (200, 150, 110), (150, 100, 70), (240, 210, 180))
HAIR_COLORS: tuple[RGB, ...] = ((24, 20, 18), (70, 50, 30), (120, 90, 50), (40, 34, 30))
