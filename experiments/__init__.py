"""The paper\x27s figures reproduced from runs of this system (`risnoma reproduce`)."""
