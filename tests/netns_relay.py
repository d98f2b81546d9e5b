"""A poor link for tests/test_netns.py: a TCP relay that delays every chunk and, for a
share of them, delays it more (this kernel has no netem).

    python tests/netns_relay.py --listen 10.231.0.1:7450 --to 10.231.0.1:7448 \
           --delay 0.05 --loss 0.05 --retransmit 0.2 --seed 1

Each chunk read from one side is written to the other ``delay`` seconds later, in order
(a chunk never overtakes the one before it). Loss: a TCP segment cannot simply vanish
from a byte stream (TLS would break), so a lost segment is modelled as what TCP makes of
it, a retransmission: with probability ``loss`` a chunk waits ``retransmit`` seconds
more, holding up everything behind it (head-of-line blocking). SIGUSR1 stalls the link
(nothing is forwarded, everything is held), SIGUSR2 resumes it. Prints ``listening`` when
ready and a JSON line of counts on SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import time


class Link:
    def __init__(self, delay: float, loss: float, retransmit: float, seed: int):
        self.delay, self.loss, self.retransmit = delay, loss, retransmit
        self.rng = random.Random(seed)
        self.flowing = asyncio.Event()
        self.flowing.set()
        self.counts = {"connections": 0, "chunks": 0, "retransmitted": 0, "bytes": 0}

    async def pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        sender = asyncio.create_task(self._send(queue, writer))
        last = 0.0
        try:
            while data := await reader.read(65536):
                due = time.monotonic() + self.delay
                if self.rng.random() < self.loss:
                    due += self.retransmit
                    self.counts["retransmitted"] += 1
                last = max(last, due)  # in order: never before the chunk ahead of it
                self.counts["chunks"] += 1
                self.counts["bytes"] += len(data)
                queue.put_nowait((last, data))
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait((last, b""))
            await sender

    async def _send(self, queue: asyncio.Queue, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                due, data = await queue.get()
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                await self.flowing.wait()
                if not data:
                    break
                writer.write(data)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()

    async def serve(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter, to: tuple[str, int]) -> None:
        self.counts["connections"] += 1
        try:
            up_r, up_w = await asyncio.open_connection(*to)
        except OSError:
            client_w.close()
            return
        await asyncio.gather(self.pump(client_r, up_w), self.pump(up_r, client_w))


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


async def main(args: argparse.Namespace) -> None:
    link = Link(args.delay, args.loss, args.retransmit, args.seed)
    to = _addr(args.to)
    server = await asyncio.start_server(lambda r, w: link.serve(r, w, to), *_addr(args.listen))
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    loop.add_signal_handler(signal.SIGUSR1, link.flowing.clear)
    loop.add_signal_handler(signal.SIGUSR2, link.flowing.set)
    loop.add_signal_handler(signal.SIGTERM, done.set)
    print("listening", flush=True)
    async with server:
        await done.wait()
    print(json.dumps(link.counts), flush=True)
    os._exit(0)  # open connections die with the process (no cancellation noise)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--listen", required=True, metavar="HOST:PORT")
    p.add_argument("--to", required=True, metavar="HOST:PORT")
    p.add_argument("--delay", type=float, default=0.05, help="[s] one way, every chunk")
    p.add_argument("--loss", type=float, default=0.05, help="share of chunks 'lost' (retransmitted)")
    p.add_argument("--retransmit", type=float, default=0.2, help="[s] extra delay of a lost chunk")
    p.add_argument("--seed", type=int, default=1)
    asyncio.run(main(p.parse_args()))
