"""The pieces of ``deploy/scale_demo.py`` (``make scale-demo``), one module per job."""
