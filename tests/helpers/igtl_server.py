"""A pyigtl OpenIGTLink server sending IMAGE messages, run as its own process by the tests.

python -m tests.helpers.igtl_server PORT [FPS] [DEVICE]
"""

import sys
import time

import numpy as np
import pyigtl


def main() -> None:
    port = int(sys.argv[1])
    fps = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    device = sys.argv[3] if len(sys.argv) > 3 else "Image"
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    rng = np.random.default_rng(0)
    base = rng.integers(20, 230, size=(1, 300, 400), dtype=np.uint8)
    print("ready", flush=True)
    k = 0
    while True:
        if server.is_connected():
            img = np.roll(base, k % 50, axis=2)
            server.send_message(pyigtl.StringMessage("hello", device_name="Status"), wait=False)
            server.send_message(pyigtl.ImageMessage(img, device_name=device), wait=False)
            k += 1
        time.sleep(1.0 / fps)


if __name__ == "__main__":
    main()
