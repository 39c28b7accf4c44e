"""Campaigns: the suggest/observe Discovery Workbench and hyper-parameter sweeps with Ray Tune.

- ``workbench``: the :class:`Workbench` facade a script or notebook drives (init, suggest,
  observe, retract, update, status), over
- ``state`` (the campaign directory, its lock and its JSON state), ``observations`` (reading,
  checking and de-duplicating observed values), ``suggest`` (proposing the next batch),
  ``update`` (retraining on everything observed; its settings in ``update_settings``) and
  ``status`` (what a campaign has seen and learned);
- ``sweeps``: Ray Tune (ASHA) sweeps over training and model settings.

Settings that also belong to training, the model or the dataset build are borrowed from
their own dataclasses (``dt.utils.settings.borrow``), not declared again.

May import every other layer; nothing in ``dt`` imports it.
"""
