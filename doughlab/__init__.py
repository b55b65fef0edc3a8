"""doughlab: learning from demonstration on deformable objects.

Layers (data flows one way): ``sim → tasks → expert → data → policies → evaluation``.
"""

__version__ = "0.1.0"
