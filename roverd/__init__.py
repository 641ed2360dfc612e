"""roverd: one asyncio daemon for a small skid-steer rover."""

__version__ = "0.1.0"
