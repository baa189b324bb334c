"""The one compiled program: its state (`carry`: Carry, Layout, the fresh carry), the loop that acts,
steps, stores, learns and evaluates (`loop`), how seeds run on one device and shard over devices
(`seeds`), frames to iterations (`schedule`), the on-device replay buffer (`replay`), the
evaluation's own episodes and video (`episodes`), and the programs kept for the process
(`programs`).

May import: `config`, `envs`, `networks`, `agent` (the program takes an agent object; it names
none). Never the run's host side (`run`), the probe (`probing`) or a command.
"""
