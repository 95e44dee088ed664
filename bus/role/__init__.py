"""What every role process shares: ``core`` (the skeleton: declarations through the key table,
liveliness token, status file, metrics, timers, the counting of rejected messages), ``options``
(common flags, the system configuration file, the status file), ``process`` (threads, logging,
stop signals) and ``files`` (writes that survive a crash and a power cut).

Imports: ``bus.wire`` and ``bus.net``; never ``bus.capture`` or a role's own package.
"""
