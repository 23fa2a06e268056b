"""The harness around every controller and the host-side instruction counter (``c/``, static C).

``pil_main.c`` is the controller process: it answers the protocol of ``protocol.py`` on
stdin/stdout, times each controller call with ``clock_gettime(CLOCK_MONOTONIC)`` and brackets
it with two marker functions, ``pil_mark_begin`` and ``pil_mark_end``, whose addresses delimit
one step in QEMU's instruction log. ``HEVMPC_PIL_FAULT=crash@K`` or ``stall@K`` in its
environment makes the K-th step (from 0) crash (a store through a null pointer) or spin forever:
the hook that tests the harness's timeouts and crash reports.

``pil_count.c`` runs on the host and reads QEMU's ``-d nochain,in_asm,exec`` log from a pipe:
each translation block's disassembly once, when it is translated (its instruction count), and
one line per executed block (``counting`` says why that is exact). Per step it counts the
instructions executed after ``pil_mark_begin`` returns and before ``pil_mark_end`` is entered,
except those of the harness itself (the call sequence in ``main``): the controller's own code and
every library function it calls (libm's ``tanh``, ...). Of those, the ones inside the
controller's section are reported apart. It prints ``total own`` per step.
"""

from __future__ import annotations

from hevmpc.pil.c_files import static_source

CONTROLLER_HEADER = "pil_controller.h"
MAIN_SOURCE = "pil_main.c"
COUNTER_SOURCE = "pil_count.c"
FAULT_VARIABLE = "HEVMPC_PIL_FAULT"
MARK_BEGIN = "pil_mark_begin"
MARK_END = "pil_mark_end"

CONTROLLER_HEADER_TEXT = static_source(CONTROLLER_HEADER)
"""What every controller gives the harness: reset, step, get and set its state."""
MAIN_TEXT = static_source(MAIN_SOURCE)
COUNTER_TEXT = static_source(COUNTER_SOURCE)
