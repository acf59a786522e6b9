"""Load test of the serving stack against the step budget, on CPU.

* ``costmodel.py``: what each model costs per batch (defaults from the paper's figures) and the capacity
  that cost model allows at best (the *ideal*).
* ``latency.py``: latency-model backends for the policy, world model and critic: they sleep according to
  the cost model (scaled by ``time_scale``) and return correctly shaped outputs; the world model schedules
  its videos on a pool of GPU slots and reports the slots' utilisation.
* ``server.py``: ``python -m services.loadtest.server``: ``robocritic serve`` with those backends registered.
* ``robots.py``: R simulated robots, each a ``RobotClient`` over gRPC, closed loop (plan, execute, re-plan).
* ``cli.py``: ``add_arguments`` / ``run``: the sweep over R, the report, ``bench/results/loadtest.json`` and
  the capacity curve.
"""
