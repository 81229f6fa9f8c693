"""pytest plugin (entry point ``pytest11``): the ``--adapter`` option of the contract suite."""
