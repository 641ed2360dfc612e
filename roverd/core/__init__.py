"""Pure maths of the rover: numpy, scipy and the standard library only; no I/O, no clock, no asyncio.

Time and dt are always arguments. tests/test_purity.py imports this package in a fresh interpreter and fails if
asyncio, aiohttp, serial or pydantic come with it.
"""
