import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

# Imported after the thread settings above, which numpy's BLAS reads at import.
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def actions(monkeypatch):
    """Every action the simulator's envs in this process execute, in order."""
    from foam.sim.env import FoamEnv

    taken = []
    step = FoamEnv.step

    def recording(self, action):
        taken.append(np.array(action))
        return step(self, action)

    monkeypatch.setattr(FoamEnv, "step", recording)
    return taken
