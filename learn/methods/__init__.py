"""The tree's methods, one module each (``METHOD = Method(...)``); learn/method.py reads them.

A module here is a method: adding one adds ``--algo NAME``, its flags and its docs row."""
