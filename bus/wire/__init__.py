"""What goes on the wire: the message types (``messages``), the one declaration of a transition
(``transition``), their bytes (``codec``: safetensors for tensors, ``control``: JSON for the
small messages), the envelope read without torch (``envelope``), the checks every received byte
passes before it is trusted (``validate``) and the schema documents MCAP stores (``schemas``).

Imports: nothing else of the bus (no session, no key table, no role): the wire format is read
the same by every process, by the recorder and by a test with no Zenoh at all.
"""
