"""The motor bridge service: intents → motor commands by the paper's rule, with a watchdog,
an emergency override, model-version checks and motion limits (see ``safety``)."""
