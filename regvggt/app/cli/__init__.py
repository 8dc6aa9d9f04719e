"""The ``regvggt`` command.

::

    regvggt demo                                     # no checkpoint, no download
    regvggt reconstruct INPUT --checkpoint CKPT --out DIR [--policy regvggt|full|xstream|infinite|evict3r]
    regvggt eval trajectory --ref GT.txt --est EST.txt [--json]
    regvggt eval depth PRED GT [--json]
    regvggt eval points PRED.ply GT.ply [--json]
    regvggt bench                                    # kernel microbenchmarks (GPU, source checkout)
    regvggt info                                     # versions, backends, GPU

``main.main`` is the entry point, ``parser.build_parser`` the argparse
parser, and each command has its module (``reconstruct``, ``evaluate``,
``bench``, ``info``, ``demo``). Errors print ``regvggt: error: ...`` on
stderr and return 2, without a traceback; Ctrl-C during ``reconstruct``
returns 130 with every output file valid up to the last finished frame.
"""
