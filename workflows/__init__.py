"""Workflows above the two packages: what a user runs that both trains (:mod:`coils`) and certifies (:mod:`verify`)."""
