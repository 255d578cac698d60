"""PyBullet scenes (DIRECT mode by default): the Panda, pouring."""

__all__: list[str] = []
