"""Child process of the SIGTERM test: trains 'forever', prints READY after its first call."""

import json
import sys

import jax
from _train_helpers import config, fit_task, make_data, make_task

printed = []


def ready(rec):
    if not printed:
        print("READY", flush=True)
        printed.append(1)


_, res = fit_task(make_task(), [config(steps=10**6, steps_per_call=50, checkpoint_every=10**6)],
                    [sys.argv[1]], data=make_data(jax.random.PRNGKey(1)), progress=False,
                    callback=ready)
print(json.dumps({"status": res[0].status, "step": res[0].step}), flush=True)
