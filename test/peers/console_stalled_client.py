"""A page that stopped reading: opens the console's /ws/stream and never reads from it.

Used by test_console_browser.py to show that one stuck page (a frozen laptop tab, a dead
Wi-Fi link) neither slows the other pages nor delays an e-stop. The receive buffer is made
small so the console's send to this client blocks within seconds.

    python console_stalled_client.py PORT
Prints "stalled client connected" once the WebSocket is open, then sleeps until killed.
"""

from __future__ import annotations

import socket
import sys
import time

from websockets.sync.client import connect


def main() -> int:
    port = int(sys.argv[1])
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    # max_queue=1: the library stops reading after one unread message, so the kernel's
    # receive buffer fills and TCP pushes back on the console.
    connection = connect(f"ws://127.0.0.1:{port}/ws/stream", sock=sock, max_queue=1)
    print("stalled client connected", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        del connection
    return 0


if __name__ == "__main__":
    sys.exit(main())
