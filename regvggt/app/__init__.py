"""The application layer: the ``regvggt`` command, the demo, inputs and outputs, and the metrics.

It sits on top of ``regvggt.model`` / ``regvggt.memory`` / ``regvggt.ops`` and
nothing below imports it. ``import regvggt`` does not load it, and its
optional libraries (Pillow, a video decoder, matplotlib, scipy, tqdm) are
imported only where they are used.

* ``errors``   -- :class:`InputError`, :class:`MissingExtra`, the ``regvggt:`` message lines
* ``runtime``  -- device and dtype resolution, ``--config`` parsing, tokens per frame, the RegVGGT policy
* ``inputs``   -- input discovery, image decoding, preprocessing; ``video`` -- the video decoders
* ``writers``  -- poses, intrinsics, depth maps, CSV and JSON files; ``ply`` -- point clouds;
  ``plots``    -- the memory plot
* ``metrics``  -- ``trajectory``, ``depth`` and ``points`` metrics
* ``cli``      -- the argparse parser and one module per command; ``demo`` and ``info``
"""
