"""
The paper's experiment as data: what is learned, what is evaluated, what it measured.

The conditions of Tables II and III (Sec. V-C and VI-D) and their published RMSE
values [mm]. The offline run (:mod:`poppet_valve_ros.experiment.offline`) and the run
through ROS both follow this plan, so their rows can be compared one by one.
"""

from dataclasses import dataclass

#: Table pressures of Sec. V-B [MPa].
TABLE_PRESSURES_MPA = (0.000, 0.050, 0.100, 0.150, 0.200, 0.250, 0.300)


@dataclass(frozen=True)
class Condition:
    """
    One evaluated row.

    Attributes
    ----------
    table : str
        ``'II'``, ``'III'`` or ``'eval'``.
    dp_init_mpa : float
        Initial pressure difference [MPa].
    ff : str
        ``'none'``, ``'ilc_no_air'``, ``'row_0.250'``, ``'row_0.300'``, ``'table'`` or
        ``'interpolated'``.
    case : int or None
        Case of Table III (1, 2, 3) or ``None``.
    paper_rmse_mm : float or None
        The paper's RMSE [mm], ``None`` where the paper has none.

    """

    table: str
    dp_init_mpa: float
    ff: str
    case: object
    paper_rmse_mm: object


#: Table II (Sec. V-C) and Table III (Sec. VI-D) of the paper.
PAPER_CONDITIONS = (
    Condition('II', 0.250, 'none', None, 0.0546),
    Condition('II', 0.250, 'table', None, 0.0080),
    Condition('II', 0.300, 'none', None, 0.1048),
    Condition('II', 0.300, 'table', None, 0.0072),
    Condition('II', 0.275, 'row_0.250', None, 0.0075),
    Condition('II', 0.275, 'row_0.300', None, 0.0157),
    Condition('II', 0.275, 'interpolated', None, 0.0058),
    Condition('III', 0.000, 'none', 1, 0.0263),
    Condition('III', 0.000, 'ilc_no_air', 2, 0.0040),
    Condition('III', 0.275, 'none', 1, 0.0480),
    Condition('III', 0.275, 'ilc_no_air', 2, 0.0291),
    Condition('III', 0.275, 'interpolated', 3, 0.0058),
)


def eval_conditions(pressures_mpa):
    """Extra rows at ``pressures_mpa`` [MPa]: no FF, the no-air ILC row, the table."""
    rows = []
    for p in pressures_mpa:
        rows += [Condition('eval', float(p), 'none', 1, None),
                 Condition('eval', float(p), 'ilc_no_air', 2, None),
                 Condition('eval', float(p), 'interpolated', 3, None)]
    return tuple(rows)
