"""The bus: the contract every process shares.

``keys`` (every key and its QoS), ``messages`` (typed, versioned messages), ``codec`` (safe
encode/decode with validation), ``session`` (Zenoh config and connection), ``process`` (role
process setup), ``router``, ``capture`` (MCAP recording), ``reading``/``inspect``/``play``.
"""
