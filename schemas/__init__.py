"""irisnav message types: one module per concern, all registered with the versioned codec."""

from schemas.arm import ArmEnable, ArmState, ArmTarget, Health, Pose, Quaternion, Vector3
from schemas.base import (
    DecodeError,
    Header,
    Malformed,
    Message,
    StageStamp,
    UnknownVersion,
    WrongType,
    decode,
    decode_any,
    encode,
    encoding_of,
    registered,
)
from schemas.eye import EyePose, EyeTruth
from schemas.image import CameraCalibration, CompressedImage, RawImage
from schemas.vision import Box, Crop, EllipseMsg, IrisFit, Regions

__all__ = [
    "ArmEnable", "ArmState", "ArmTarget", "Box", "CameraCalibration", "CompressedImage", "Crop",
    "DecodeError", "EllipseMsg", "EyePose", "EyeTruth", "Header", "Health", "IrisFit", "Malformed", "Message",
    "Pose", "Quaternion", "RawImage", "Regions", "StageStamp", "UnknownVersion", "Vector3", "WrongType",
    "decode", "decode_any", "encode", "encoding_of", "registered",
]
