"""One module per fault kind: the per-message decision or action, nothing else.

The per-topic chain (``faultplane_agent.chain``) composes them: drop, then corrupt, then
delay.
"""
