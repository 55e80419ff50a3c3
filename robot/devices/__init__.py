"""Device interfaces (``base``) and their implementations: ``sim`` and, later, real drivers."""
