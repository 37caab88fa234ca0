"""Goal imagination (``foam imagine``): the goal image drawn from the first frame and the
instruction with an InstructPix2Pix-style model (diffusers), for VLM-FoAM.

``load_provider`` is the hook of ``foam.goal.providers.GeneratedGoal``. Submodules: ``config``
(ImagineConfig), ``pairs`` (training triplets), ``model`` (the small and the pretrained model),
``training`` (``foam imagine train``), ``metrics`` (``foam imagine eval``), ``provider``.
"""

from foam.goal.imagine.provider import ImaginedGoal, ImaginedGoals, load_provider

__all__ = ["ImaginedGoal", "ImaginedGoals", "load_provider"]
