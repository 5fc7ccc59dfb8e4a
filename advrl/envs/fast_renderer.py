"""Placeholder: replaced by the fast renderer implementation."""


class FastRenderer:
    def render(self, env):
        raise NotImplementedError
