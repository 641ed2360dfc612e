"""Codecs: bytes to messages and back (Arduino wire format, SensorServer JSON, NMEA). Pure, no I/O."""
