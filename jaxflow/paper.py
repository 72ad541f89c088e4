"""Numbers printed in the paper, with their location. Nothing here is computed."""

#: Table 1, row "experiments": stopping times [s] at theta = 19, 22, 24 deg (from Figure 2).
TABLE1_EXPERIMENT_T_STOP = {19.0: 0.94, 22.0: 1.3, 24.0: 3.3}
#: Table 1, row "inviscid model": U0(h)/S [s] for the linear profile, two significant figures.
TABLE1_INVISCID_T_STOP = {19.0: 0.79, 22.0: 1.4, 24.0: 2.8}
#: Eq. (36): t_c, b0 - b_min and b'_inf coefficients.
SCALE_LAW_CONSTANTS = {"t_c": 0.15, "penetration": 0.43, "bdot_inf": 0.95}
#: Section 4.4, nu = 1e-5 m^2/s: (b0 - b_min [m], t_c [s]) by slope [deg].
SECTION_4_4_PENETRATION = {24.0: (8e-4, 5e-2), 19.0: (2e-4, 4e-3)}
