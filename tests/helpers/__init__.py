"""Helpers that several test modules use, one module per concern; the shared fixtures live in tests/conftest.py.

Test modules import from here, never from another test module or from a conftest.
"""
