"""The eye model and working distance shared by the pose stage, the arm, the recorder and the simulated eye (mm).

The eyeball centre lies ``sqrt(EYEBALL_RADIUS_MM^2 - IRIS_RADIUS_MM^2)`` (about 10.45 mm) behind the iris centre.
"""

from __future__ import annotations

import math

#: iris (limbus) radius of the eye model, 11.8 mm across: the pose stage's default for the paper's setup
IRIS_RADIUS_MM = 5.9
#: eyeball radius of the eye model (a 24 mm eyeball); with the iris radius it places the eyeball centre
EYEBALL_RADIUS_MM = 12.0
#: how far the eyeball centre lies behind the iris centre, along the gaze normal (10.45 mm)
LIMBUS_DEPTH_MM = math.sqrt(EYEBALL_RADIUS_MM**2 - IRIS_RADIUS_MM**2)
#: camera-to-iris distance the arm holds on the gaze axis (the paper's arm reached 209.36 mm mean, 206-213 mm)
STANDOFF_MM = 210.0
#: an eye opening (the visible eye, lid corner to lid corner) is 2.2-3 iris diameters wide (28 mm against 11.8 mm;
#: the real training photos' eye-region boxes: up to 3.3): an "iris" box narrower than the opening / this is too
#: small for an iris, a pupil perhaps (fit's eye-size check and pupil boxes, detect's wider crop)
EYE_OPENING_MAX_IRIS_RATIO = 3.4
