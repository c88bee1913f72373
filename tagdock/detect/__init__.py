"""AprilTag detection and per-tag pose.

Corners are reported in CONTRACT order (top-left, top-right, bottom-right,
bottom-left of the tag as printed upright, i.e. the reference images), in
OpenCV pixel coordinates (the centre of the top-left pixel is (0, 0)); pinned
by tests on the AprilTag 3 library's corners in real photos.

Pipeline (:class:`Detector`, in :mod:`~tagdock.detect.detector`), made to keep
seeing in turbid, dim water and at range:

- :mod:`~tagdock.detect.image`: the grey image from the camera's frame (8-bit,
  16-bit or float).
- :mod:`~tagdock.detect.threshold` and :mod:`~tagdock.detect.quads`: as AprilTag 3
  does, a threshold per small tile midway between its neighbourhood's minimum
  and maximum, wherever that spans more than a few noise levels (a tag of 6
  grey levels is cut as cleanly as one of 200); the dark regions enclosed by
  light ones are traced on a pyramid (decimated by 2 from 1280 x 720) and the
  nearly convex quadrilaterals among them become candidates.
- :mod:`~tagdock.detect.decode`: every candidate read at full resolution, with
  the tag's own black and white levels (planes across the tag: a lamp's
  fall-off does not tip cells), at most 2 corrected bits and a dark border.
- :mod:`~tagdock.detect.edges`: the corners refined at full resolution by
  fitting the four outer edges (:func:`refine_edges`) in linear light (the
  camera's gamma undone), in undistorted coordinates through
  :mod:`~tagdock.detect.lens`' table: median errors of a few hundredths of a
  pixel on exact synthetic tags, about 0.1 px on the simulated tank and on
  independent underwater images.
- :mod:`~tagdock.detect.pose`: per tag, ``solvePnPGeneric(...,
  SOLVEPNP_IPPE_SQUARE)`` gives ``camera_T_tag`` and its ambiguous twin, each with
  its reprojection error; then the gates.
- :mod:`~tagdock.detect.quality`: per tag its contrast, corrected bits, edge
  width and the noise of each corner (``corner_sigma_px``), which covers the
  real corner error (checked against ground truth).

:mod:`~tagdock.detect.config` holds the tag spec and the detector's options,
:mod:`~tagdock.detect.flags` the command-line flags that set them.
"""

from tagdock.detect.config import DICTIONARIES, REFINE_MODES, DetectorConfig, TagSpec
from tagdock.detect.decode import Codebook, Reads, codebook, decode_quads
from tagdock.detect.detector import Detector, FrameDetections
from tagdock.detect.edges import refine_edges, refine_subpix
from tagdock.detect.image import to_grey
from tagdock.detect.lens import LensTable
from tagdock.detect.pose import TagDetection, mean_side_px, tag_pose_ippe
from tagdock.detect.quads import offset_quads

__all__ = [
    "DICTIONARIES",
    "REFINE_MODES",
    "Codebook",
    "Detector",
    "DetectorConfig",
    "FrameDetections",
    "LensTable",
    "Reads",
    "TagDetection",
    "TagSpec",
    "codebook",
    "decode_quads",
    "mean_side_px",
    "offset_quads",
    "refine_edges",
    "refine_subpix",
    "tag_pose_ippe",
    "to_grey",
]
