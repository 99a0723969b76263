"""Running runs: the options a process gets (``settings``, ``limits``, ``keys``), ``train`` and
its children (``run``, ``waiting``), playing episodes (``evaluate``, ``candidates``, the
``evaluator``, ``levels``, ``video``), and many runs at once, here or on Ray (``execute``,
``tally``, ``cores``, ``cluster``)."""
