"""Safety: the interlock verdict (pure), the operator state machine with latched faults.

Power may be above zero only when :func:`safety.interlocks.evaluate` says so, and the loop
writes nothing to the power output but its verdict.
"""
