"""An OpenIGTLink client on pyigtl, run as its own process by the tests (so that its threads
and its work stay out of the daemon's GIL):

    python -m tests.helpers.igtl_client PORT SECONDS OUT.jsonl

First pyigtl's own ``OpenIGTLinkClient`` waits for one IMAGE (what a pyigtl user does), then a
plain socket decodes every message with pyigtl's codec, in order, for SECONDS, and writes one
JSON line per message: type, device, and the matrix, string or image size and checksum.
"""

import json
import socket
import sys
import time

import numpy as np
import pyigtl

HEADER = pyigtl.MessageBase.IGTL_HEADER_SIZE


def _recv(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("server closed the connection")
        buf += chunk
    return buf


def main() -> int:
    port, seconds, out = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    first = client.wait_for_message("Image_center", timeout=30)
    client.stop()
    with open(out, "w") as f:
        if first is None:
            f.write(json.dumps({"error": "no IMAGE within 30 s"}) + "\n")
            return 1
        f.write(
            json.dumps({"first_image": list(first.image.shape), "matrix": first.ijk_to_world_matrix.tolist()}) + "\n"
        )
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            fields = pyigtl.MessageBase.parse_header(_recv(sock, HEADER))
            body = _recv(sock, fields["body_size"])
            msg = pyigtl.MessageBase.create_message(fields["message_type"])
            msg.unpack(fields, body)
            rec = {"type": fields["message_type"], "device": msg.device_name, "t": time.monotonic()}
            if isinstance(msg, pyigtl.ImageMessage):
                rec |= {"shape": list(msg.image.shape), "matrix": np.asarray(msg.ijk_to_world_matrix).tolist()}
                rec["mean"] = float(msg.image.mean())
            elif isinstance(msg, pyigtl.TransformMessage):
                rec["matrix"] = np.asarray(msg.matrix).tolist()
            elif isinstance(msg, pyigtl.StringMessage):
                rec["string"] = msg.string
            f.write(json.dumps(rec) + "\n")
        sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
