"""shearwarp-cl: shear-warp volume rendering (Lacroute & Levoy 1994) with OpenCL kernels.

The data flows one way: ``Volume`` -> classification (``TransferFunction``, ``Shading``) ->
run-length encoding -> compositing kernel -> warp kernel -> image::

    from shearwarp_cl import Volume, Renderer, Camera, preset, save_image
    renderer = Renderer(Volume(data, spacing=(dz, dy, dx)), preset("ct-bone"))
    image = renderer.render(Camera.orbit(azimuth=30, elevation=20), size=(512, 512))
    save_image("head.png", image)
"""

from .camera import Camera
from .errors import DeviceError, InputError, ShearWarpError
from .io import load_volume, read_image, save_image
from .render import Renderer
from .shading import Light, Shading
from .transfer import PRESETS, TransferFunction, preset
from .volume import Volume, demo_volume

__all__ = [
    "Camera", "DeviceError", "InputError", "Light", "PRESETS", "Renderer", "Shading",
    "ShearWarpError", "TransferFunction", "Volume", "demo_volume", "load_volume", "preset",
    "read_image", "save_image",
]
__version__ = "0.1.0"
