"""The errors of an observation the policy cannot use; the server answers them with HTTP 400."""

from __future__ import annotations


class PolicyInputError(ValueError):
    """An observation the policy cannot use (bad shape, dtype, missing field, unknown domain...)."""


class UnknownDomainError(PolicyInputError):
    """The requested domain is not in the checkpoint's registry."""
