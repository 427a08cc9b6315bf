"""Pure protocol definitions shared by the drivers and the simulated machine.

Nothing here does I/O: register maps are data, frame codecs are pure encode/decode, so every
byte on the wire can be tested without a transport.
"""
