"""UVC / V4L2 frame grabbers (the Epiphan DVI2USB 3.0 of the breast paper) through OpenCV.

The grabber sees the scanner's whole screen; we convert to 8-bit grey, crop the image area
(``clip_px``) and optionally undo studio-swing (16-235) levels. The device is chosen by path
or by USB vendor / product / serial, resolved through sysfs at every (re)connect, so a replug
into another port still finds the right probe's grabber.

Capture runs on one thread per grabber that spends its time inside OpenCV (which releases the
GIL), handing frames to the event loop with ``call_soon_threadsafe``. When the device goes away
the thread reports it, keeps retrying every ``reconnect_s``, and reports recovery; unplugging
never raises into the daemon. A grabbed frame the plane cannot use (``clip_px`` outside the
capture, or a size other than the plane's configured one after the clip) faults the source with
a named :class:`DeviceProtocolError`, raised by the next ``next_frame`` (the capture goes on);
any other error ends the thread with the stream lost and its reason, never a thread that died
unseen.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import structlog

from drivers.base import DeviceState, PlaneSpec
from drivers.errors import DeviceNotConnected, DeviceProtocolError
from drivers.imaging.config import V4l2FramesBackend
from drivers.imaging.source import FrameSourceBase

log = structlog.get_logger("v4l2")


def resolve_device(opts, sysfs: Path = Path("/sys")) -> str:
    """The /dev/videoN path for the configured device (by path, or by USB ids and serial)."""
    if opts.usb_vendor is None:
        return opts.device
    want = (opts.usb_vendor.lower(), (opts.usb_product or "").lower(), opts.usb_serial)
    found = []
    for node in sorted((sysfs / "class" / "video4linux").glob("video*")):
        dev = (node / "device").resolve()
        usb = dev.parent  # the interface's parent is the USB device
        try:
            vid = (usb / "idVendor").read_text().strip().lower()
            pid = (usb / "idProduct").read_text().strip().lower()
        except OSError:
            continue
        serial = (usb / "serial").read_text().strip() if (usb / "serial").exists() else None
        index = (node / "index").read_text().strip() if (node / "index").exists() else "0"
        if (
            vid == want[0]
            and (not want[1] or pid == want[1])
            and (want[2] is None or serial == want[2])
            and index == "0"
        ):
            found.append(f"/dev/{node.name}")
    if not found:
        ids = f"{opts.usb_vendor}:{opts.usb_product or '*'}" + (f" serial {opts.usb_serial}" if opts.usb_serial else "")
        raise DeviceNotConnected("v4l2", f"no video capture device with USB id {ids}")
    if len(found) > 1:
        raise DeviceNotConnected("v4l2", f"USB id matches several grabbers {found}: add usb_serial")
    return found[0]


def studio_swing_lut() -> np.ndarray:
    """Map 16..235 (limited range) to 0..255."""
    x = np.arange(256, dtype=np.float32)
    return np.clip(np.round((x - 16.0) * 255.0 / 219.0), 0, 255).astype(np.uint8)


def _rect(v: list[int]) -> tuple[int, int, int, int]:
    """x, y, w, h (px) from the configuration's list (whose validation fixed its length at 4)."""
    x, y, w, h = v
    return (x, y, w, h)


def process(img: np.ndarray, clip: tuple[int, int, int, int] | None, lut: np.ndarray | None) -> np.ndarray:
    """Grey, cropped, range-fixed 8-bit frame from what the grabber delivered."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if clip is not None:
        x, y, w, h = clip
        if x + w > img.shape[1] or y + h > img.shape[0]:
            raise ValueError(f"clip {clip} outside the {img.shape[1]}x{img.shape[0]} capture")
        img = img[y : y + h, x : x + w]
    if lut is not None:
        img = cv2.LUT(img, lut)
    return np.ascontiguousarray(img)


class V4l2Source(FrameSourceBase):
    """One grabber = one imaging plane."""

    def __init__(self, cfg: V4l2FramesBackend, spec: PlaneSpec, ctx: object = None):
        super().__init__(spec)
        self._o = cfg
        self._lut = studio_swing_lut() if self._o.studio_swing else None
        self._clip = _rect(self._o.clip_px) if self._o.clip_px else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.path: str | None = None

    def _open(self) -> cv2.VideoCapture:
        path = resolve_device(self._o)
        if not Path(path).exists():
            raise DeviceNotConnected(self.name, f"{path} does not exist (grabber unplugged?)")
        cap = cv2.VideoCapture(path, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise DeviceNotConnected(self.name, f"cannot open {path} with V4L2 (busy, or no permission: group video?)")
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self._o.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self._o.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self._o.height)
        cap.set(cv2.CAP_PROP_FPS, self._o.fps)
        self.path = path
        return cap

    async def connect(self) -> None:
        """Open the grabber (DeviceNotConnected with the reason) and start its capture thread."""
        if self._state in (DeviceState.INACTIVE, DeviceState.ACTIVE):
            return
        cap = self._open()  # raises DeviceNotConnected with the reason; nothing is left open
        self._loop = asyncio.get_running_loop()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(cap,), name=f"v4l2-{self._plane.name}", daemon=True)
        self._thread.start()
        self._set_state(DeviceState.INACTIVE, path=self.path)  # "device" is the log line's own key

    def _run(self, cap: cv2.VideoCapture | None) -> None:
        loop = self._loop
        assert loop is not None, "connect() sets the loop before it starts this thread"
        try:
            self._capture(loop, cap)
        except Exception as exc:  # a bug or a foreign error: the stream is lost, with why, not a silent end
            log.error("grabber_thread_failed", device=self.path, error=repr(exc))
            try:
                loop.call_soon_threadsafe(self._lose, f"V4L2 capture thread failed: {exc!r}")
            except RuntimeError:
                pass  # the loop is closed: the daemon is gone

    def _capture(self, loop: asyncio.AbstractEventLoop, cap: cv2.VideoCapture | None) -> None:
        lost = False
        refused = False  # a frame was refused since the last good one (logged once)
        want = (self._plane.height_px, self._plane.width_px)
        while not self._stop.is_set():
            if cap is None:
                try:
                    cap = self._open()
                    if lost:
                        log.warning("grabber_recovered", device=self.path, plane=self._plane.name)
                        lost = False
                except DeviceNotConnected:
                    self._stop.wait(self._o.reconnect_s)
                    continue
            ok, img = cap.read()
            t = time.monotonic()
            if not ok or img is None:
                cap.release()
                cap = None
                if not lost:
                    lost = True
                    log.error("grabber_lost", device=self.path, plane=self._plane.name)
                continue
            try:
                frame = process(img, self._clip, self._lut)
                if frame.shape != want:
                    raise ValueError(
                        f"grabbed frame {frame.shape[1]}x{frame.shape[0]} px (after clip_px), but plane "
                        f"{self._plane.name!r} is configured as {want[1]}x{want[0]} px"
                    )
            except ValueError as exc:
                if not refused:
                    log.error("grabber_bad_frame", device=self.path, error=str(exc))
                    refused = True
                loop.call_soon_threadsafe(self._refuse, DeviceProtocolError(self.name, str(exc)))
                continue
            refused = False
            frame.flags.writeable = False
            loop.call_soon_threadsafe(self._deliver, frame, t)
        if cap is not None:
            cap.release()

    def _deliver(self, img: np.ndarray, t: float) -> None:
        """On the loop: the grabbed image (captured at monotonic time ``t``, s) as the next frame."""
        self._push(self._frame(img, t))

    async def close(self) -> None:
        """Stop the capture thread and release the grabber: CLOSED."""
        self._stop.set()
        if self._thread is not None:
            t, self._thread = self._thread, None
            deadline = time.monotonic() + 3.0
            while t.is_alive() and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        await super().close()
