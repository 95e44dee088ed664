"""How processes reach each other: Zenoh sessions opened one way for every role (``session``),
the router every byte goes through (``router``), every key of a run with its publisher,
subscribers and QoS (``keys``), certificates and the router's access rules (``secure``), and ids
handed out through liveliness (``claim``).

Imports: nothing else of the bus (the wire format is carried as bytes here, never decoded).
"""
