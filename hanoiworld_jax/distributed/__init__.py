"""Ray backends (host; the optional extra ``pip install -e '.[ray]'``).

The only package that imports Ray; nothing outside it does, and the single-machine path (the
subprocess collector, the local evaluation harness, the process-pool grid) never loads it.

- :mod:`~hanoiworld_jax.distributed.runtime`: starting or joining a cluster, actor options,
  pinning an actor's threads;
- :mod:`~hanoiworld_jax.distributed.collectors`: collector actors (envs + frozen encoder + act
  function on a copy of the parameters) behind the collection interface of ``train``;
- :mod:`~hanoiworld_jax.distributed.evaluation`: the evaluation protocol's episodes spread over
  actors, records identical to the local harness's;
- :mod:`~hanoiworld_jax.distributed.grid`: each (agent, task, seed) of the paper grid as a Ray
  task.
"""
