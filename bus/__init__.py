"""The bus: the contract every process shares, in four rooms by what they do.

- ``wire``: what goes on the wire. The messages and the one transition declaration, their
  encoding and the checks every received byte passes, the MCAP schema documents.
- ``net``: how processes reach each other. Zenoh sessions, the router, every key and its QoS,
  certificates and access rules, ids claimed through liveliness.
- ``capture``: the run's traffic on disk. Recording to MCAP, reading it back, inspecting it and
  playing it again.
- ``role``: what every role process shares. Its skeleton (declarations, liveliness, status,
  metrics), its flags and configuration file, its process set-up, files that survive crashes.

Beside them: ``cli`` (the bus's commands: ``risnoma router | record | inspect | play``) and
``testing`` (valid messages of every type, free ports, a small system configuration: for tests
and benchmarks). The import rule: ``wire`` imports no other room; ``net`` imports no other room;
``capture`` imports ``wire`` and ``net``, never ``role``; ``role`` imports ``wire`` and ``net``.
"""
