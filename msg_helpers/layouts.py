"""The graph's message layouts as functions of the dimension :math:`D` (1, 2 or 3).

Every size and label here is what :mod:`msg_helpers.codec` documents; the D = 2 values are the
module constants (``STATE_LABEL``, ``DONE_ROW_LABEL``, ...).
"""

from __future__ import annotations

#: The dimensions the messages carry: geometry_msgs vectors have three components.
SUPPORTED_DOF = (1, 2, 3)
#: Coordinate names, in order; D uses the first D.
AXES = ('x', 'y', 'z')
#: Labels of the two dims of a ``stiffness`` message (rows and columns of :math:`K_t`).
STIFFNESS_LABELS = ('rows', 'cols')
#: ``header.frame_id`` of ``command`` and ``desired`` messages.
FRAME_ID = 'world'


def check_n_dof(n_dof) -> int:
    """Return ``n_dof`` as an int if it is a supported dimension, else raise ValueError.

    Raises
    ------
    ValueError
        Naming the value and the supported dimensions.
    """
    if isinstance(n_dof, bool) or not isinstance(n_dof, int) or n_dof not in SUPPORTED_DOF:
        raise ValueError(
            f'the messages carry D in {SUPPORTED_DOF} degrees of freedom, got D = {n_dof!r}'
        )
    return int(n_dof)


def dof_of_length(n: int, per: int, offset: int, what: str) -> int:
    """Return the D for which ``offset + per * D == n``; ValueError if there is none in 1..3."""
    D, rest = divmod(n - offset, per)
    if rest or D not in SUPPORTED_DOF:
        raise ValueError(
            f'{what} of {n} numbers matches no supported D {SUPPORTED_DOF} '
            f'(it must hold {offset} + {per} D)'
        )
    return D


def _names(prefix: str, D: int) -> list[str]:
    return [prefix + a for a in AXES[: check_n_dof(D)]]


def state_size(n_dof: int = 2) -> int:
    """Numbers of a ``state`` message: rollout_id, step, t, x (D), v (D)."""
    return 3 + 2 * check_n_dof(n_dof)


def state_label(n_dof: int = 2) -> str:
    """Return the single dim label of a ``state`` message, e.g. ``rollout_id,step,t,x,y,vx,vy``."""
    return ','.join(['rollout_id', 'step', 't', *_names('', n_dof), *_names('v', n_dof)])


def done_row_size(n_dof: int = 2) -> int:
    """Columns of a ``rollout/done`` row: t, x (D), v (D), a (D)."""
    return 1 + 3 * check_n_dof(n_dof)


def done_row_label(n_dof: int = 2) -> str:
    """Return the label of a ``rollout/done`` row dim, e.g. ``t,x,y,vx,vy,ax,ay``."""
    return ','.join(['t', *_names('', n_dof), *_names('v', n_dof), *_names('a', n_dof)])


def done_head(n_dof: int = 2) -> int:
    """Numbers before a ``rollout/done``'s rows: rollout_id, status, steps, final x (D), v (D)."""
    return 3 + 2 * check_n_dof(n_dof)


#: The D = 2 layouts, as named constants.
STATE_LABEL = state_label(2)
STATE_SIZE = state_size(2)
DONE_ROW_LABEL = done_row_label(2)
DONE_ROW_SIZE = done_row_size(2)
DONE_HEAD = done_head(2)
