"""The kernel ops, one file each: argument checks, the ``torch.library`` op and
its fake, and the implementation per backend (``dispatch.py`` says which
backends can run an input, and why not). ``reference.py`` is the pure-PyTorch
definition of every op."""
