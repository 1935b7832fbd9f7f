"""Configuration models of the frame sources (``[imaging.planes.source]``), one per backend."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from drivers.settings import Model


class SimFramesBackend(Model):
    """Frames rendered by the simulated treatment room (a separate process)."""

    backend: Literal["sim"] = "sim"


class ReplayFramesBackend(Model):
    """Frames from a recording: a video file, a folder of PNG/TIFF frames, or a PLUS sequence."""

    backend: Literal["replay"] = "replay"
    path: str = Field(min_length=1, description="video file, frame folder, or .igs.mha / .igs.nrrd file")
    pace: Literal["timestamps", "fast"] = Field(
        "timestamps", description="real time at the recording's timestamps, or as fast as read"
    )
    speed: float = Field(1.0, gt=0, le=100, description="playback speed factor for pace = timestamps")
    loop: bool = Field(False, description="start again at the end")
    fps: float = Field(30.0, gt=0, le=1000, description="frame rate of a PNG/TIFF folder (it has no timestamps), Hz")
    plane: str | None = Field(
        None, description="in a session recording (.h5): the plane to replay; default this plane's name"
    )


class V4l2FramesBackend(Model):
    """A UVC / V4L2 frame grabber (e.g. Epiphan DVI2USB 3.0) capturing the scanner's screen."""

    backend: Literal["v4l2"] = "v4l2"
    device: str = Field("/dev/video0", description="device path; ignored when usb_vendor is set")
    usb_vendor: str | None = Field(
        None, pattern=r"^[0-9a-fA-F]{4}$", description="USB vendor id (hex), e.g. 2b77 for Epiphan"
    )
    usb_product: str | None = Field(None, pattern=r"^[0-9a-fA-F]{4}$", description="USB product id (hex)")
    usb_serial: str | None = Field(None, description="USB serial number, to tell two grabbers apart")
    width: int = Field(1920, ge=16, le=8192, description="capture width, px")
    height: int = Field(1080, ge=16, le=8192, description="capture height, px")
    fps: float = Field(30.0, gt=0, le=240, description="capture rate, Hz")
    fourcc: str = Field("YUYV", min_length=4, max_length=4, description="pixel format: YUYV, MJPG, GREY, ...")
    clip_px: list[Annotated[int, Field(ge=0)]] | None = Field(
        None, min_length=4, max_length=4, description="x, y, w, h of the scanner's image area on its screen, px"
    )
    studio_swing: bool = Field(False, description="expand 16-235 levels to 0-255")
    reconnect_s: float = Field(1.0, gt=0, le=60, description="retry period after the grabber is lost, s")


class IgtlFramesBackend(Model):
    """B-mode images as OpenIGTLink IMAGE messages (PlusServer, a scanner's research interface)."""

    backend: Literal["igtl"] = "igtl"
    host: str = Field("127.0.0.1", min_length=1)
    port: int = Field(18944, ge=1, le=65535)
    device_name: str | None = Field("Image", description="IMAGE device name to use; None takes any")
    connect_timeout_s: float = Field(2.0, gt=0, le=60)
    reconnect_s: float = Field(1.0, gt=0, le=60, description="retry period after the server is lost, s")
    clock: Literal["arrival", "sender"] = Field(
        "arrival",
        description="capture time: the arrival time minus latency_ms, "
        "or the message's timestamp when the sender stamps it with this host's CLOCK_MONOTONIC",
    )
    latency_ms: float = Field(
        0.0, ge=0, le=1000, description="acquisition-to-arrival latency of the scanner and link, ms (measured)"
    )
