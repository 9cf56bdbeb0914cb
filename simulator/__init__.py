"""A simulator of RealMan arm controllers, for tests and demos without an arm."""
