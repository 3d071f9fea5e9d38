"""Imported first by the package: keeps third-party import-time noise off the commands' stderr.

bitsandbytes (which pyiqa pulls in, and diffusers imports when it is installed) logs a warning at import on CPUs with
AVX512-BF16 when it cannot fetch a hub kernel, which offline is always. cdgs-gen's and cdgs-eval's stderr is for
their own messages (one line per error), so that one logger is raised to ERROR; nothing else is touched.
"""

import logging

logging.getLogger("bitsandbytes.backends.cpu.ops").setLevel(logging.ERROR)
