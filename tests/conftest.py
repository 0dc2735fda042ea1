"""Settings every test shares.

``scenemark train`` and the page's Train button default to the preset "auto", which is fast on a
CPU with AMX (or a GPU) and transfer elsewhere (``server.runs.pipeline.choose_preset``, tested on
its own in tests/test_pipeline.py). The suite pins it to fast, so that it runs the same tests on
every machine; worker processes inherit it.
"""

import os

os.environ["SCENEMARK_PRESET"] = "fast"
