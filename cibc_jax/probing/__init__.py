"""The style-bias probe's library, apart from its command (`cibc_jax.probe`): the states it measures
on (`states`: rollouts, content targets, pooling, renders), the layers' records and summaries
(`measure`), the statistics (`stats`, numpy only), and the probe beside a run's evaluations
(`training`).

Named `probing`, not `probe`: `python -m cibc_jax.probe` is the command's module, and a package of
the same name would take its place.

May import: `config`, `envs`, `agent`, `program`. Never the run's host side (`run`: it imports this
package) or a command.
"""
