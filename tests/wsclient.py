"""A small websocket test client: real `websockets` connections to a live server."""

from __future__ import annotations

import asyncio
import json
import time

from websockets.asyncio.client import ClientConnection, connect

from tests.timeouts import timeout


class Client:
    def __init__(self, ws: ClientConnection):
        self.ws = ws

    @classmethod
    async def open(cls, url: str, *, role: str, token: str, hello: bool = True) -> Client:
        ws = await connect(url, max_size=16 * 1024 * 1024)
        client = cls(ws)
        if hello:
            await client.send(
                {"type": "hello", "version": 1, "role": role, "token": token, "client": "pytest"}
            )
            welcome = await client.recv()
            assert welcome["type"] == "welcome", welcome
            client.welcome = welcome
        return client

    async def send(self, message) -> None:
        await self.ws.send(message if isinstance(message, str) else json.dumps(message))

    async def recv(self, seconds: float = 5.0) -> dict:
        return json.loads(await asyncio.wait_for(self.ws.recv(), timeout(seconds)))

    async def expect(self, type_: str, seconds: float = 10.0, **fields) -> dict:
        """Read until a message of `type_` (and matching `fields`) arrives."""
        deadline = time.monotonic() + timeout(seconds)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {type_} {fields} within {seconds} s")
            message = await self.recv(left)
            if message["type"] == type_ and all(message.get(k) == v for k, v in fields.items()):
                return message

    async def close(self) -> None:
        await self.ws.close()


def now_ns() -> int:
    return time.time_ns()


RATINGS = {"competence": 4, "surprise": 2, "intention": 5}


async def answer_prompts(client: Client, count: int, ratings: dict | None = None) -> list[str]:
    """As the VR world: answer the next `count` prompts as they come; return their ids."""
    answered = []
    while len(answered) < count:
        message = await client.expect("pause", 30)
        if message.get("prompt"):
            prompt_id = message["prompt"]["id"]
            await client.send(
                {
                    "type": "answer",
                    "prompt_id": prompt_id,
                    "ratings": ratings or RATINGS,
                    "tapped_at": now_ns(),
                }
            )
            ack = await client.expect("answer_ack", 10, prompt_id=prompt_id)
            assert ack["duplicate"] is False
            answered.append(prompt_id)
    return answered
