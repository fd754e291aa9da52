"""The names of the 73 facial features (SRanipal SDK, Vive Pro Eye), in their fixed order.

Face frames carry the values as a list in exactly this order (docs/wire-protocol.md).
"""

from __future__ import annotations

_XYZ = ("x", "y", "z")
_XY = ("x", "y")

EYE_FEATURES: tuple[str, ...] = (
    *(f"gaze_origin_mm_left_{a}" for a in _XYZ),
    *(f"gaze_origin_mm_right_{a}" for a in _XYZ),
    *(f"gaze_direction_normalized_left_{a}" for a in _XYZ),
    *(f"gaze_direction_normalized_right_{a}" for a in _XYZ),
    "pupil_diameter_mm_left",
    "pupil_diameter_mm_right",
    "eye_openness_left",
    "eye_openness_right",
    *(f"pupil_position_in_sensor_area_left_{a}" for a in _XY),
    *(f"pupil_position_in_sensor_area_right_{a}" for a in _XY),
    *(f"gaze_origin_mm_combined_{a}" for a in _XYZ),
    *(f"gaze_direction_normalized_combined_{a}" for a in _XYZ),
    "pupil_diameter_mm_combined",
    "eye_openness_combined",
    *(f"pupil_position_in_sensor_area_combined_{a}" for a in _XY),
    "eye_wide_left",
    "eye_wide_right",
    "eye_squeeze_left",
    "eye_squeeze_right",
    "eye_frown_left",
    "eye_frown_right",
)

# The SDK's LipShape_v2 enum, indices 0-36, in order.
LIP_FEATURES: tuple[str, ...] = (
    "jaw_right",
    "jaw_left",
    "jaw_forward",
    "jaw_open",
    "mouth_ape_shape",
    "mouth_upper_right",
    "mouth_upper_left",
    "mouth_lower_right",
    "mouth_lower_left",
    "mouth_upper_overturn",
    "mouth_lower_overturn",
    "mouth_pout",
    "mouth_smile_right",
    "mouth_smile_left",
    "mouth_sad_right",
    "mouth_sad_left",
    "cheek_puff_right",
    "cheek_puff_left",
    "cheek_suck",
    "mouth_upper_upright",
    "mouth_upper_upleft",
    "mouth_lower_downright",
    "mouth_lower_downleft",
    "mouth_upper_inside",
    "mouth_lower_inside",
    "mouth_lower_overlay",
    "tongue_longstep1",
    "tongue_left",
    "tongue_right",
    "tongue_up",
    "tongue_down",
    "tongue_roll",
    "tongue_longstep2",
    "tongue_upright_morph",
    "tongue_upleft_morph",
    "tongue_downright_morph",
    "tongue_downleft_morph",
)

FACIAL_FEATURES: tuple[str, ...] = EYE_FEATURES + LIP_FEATURES

assert len(EYE_FEATURES) == 36 and len(LIP_FEATURES) == 37 and len(FACIAL_FEATURES) == 73
