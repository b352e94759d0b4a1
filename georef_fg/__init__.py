"""georef_fg: information-based georeferencing of kinematic multi-sensor systems (MSS).

Laser points of a car or drone are fitted onto the planes of a LoD-2 building model and a DTM,
epoch by epoch, by the thesis IEKF/LKF or by GTSAM factor graphs (iSAM2 filter, smoothers).
"""
import logging

__version__ = "0.1.0"
logging.getLogger(__name__).addHandler(logging.NullHandler())
