"""Synthetic front-view driving videos with exact ground truth (the embedded default dataset).

A seeded renderer (OpenCV/numpy) of a campus drive: perspective road with moving lane marks,
roadside buildings, trees, lamps and parked cars, sky; turns (TR) bend the road and sweep the
scene sideways; alerting traffic (AT) is a pedestrian, cyclist or car on the carriageway close
ahead; everything else is straight road (SR). Zone styles (teaching, residential, landscape)
change colours, textures and lighting independently of the category.

    drive = render_drive(DriveConfig(seed=0, route="part1", minutes=0.5))
    paths = write_drive(drive, "out", "part1")
    generate_demo("out")  # part1 + part2, 3 minutes each at 640x360, 15 fps
"""

from .drive import (
    ROUTES,
    Drive,
    DriveConfig,
    SynthConfigError,
    demo_configs,
    generate_demo,
    label_shares,
    render_drive,
    write_drive,
)
from .plan import CODES, SEGMENT_SECONDS, max_reaction_frames

__all__ = [
    "CODES", "ROUTES", "SEGMENT_SECONDS", "Drive", "DriveConfig", "SynthConfigError", "demo_configs",
    "generate_demo", "label_shares", "max_reaction_frames", "render_drive", "write_drive",
]
