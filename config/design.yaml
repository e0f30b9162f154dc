# Assumptions of the structural design model (paper, section 3; docs/DESIGN.md).
#
# The paper gives the equations and Table 1 but leaves these open. Every value here is also the default
# in ssgmt_rt/design/assumptions.py; a key left out takes that default, an unknown key is an error.
# Physical values are SI with the unit in the name; the geometry a user types is in mm (`_mm`).
#
#   ssgmt design evaluate [--config THIS_FILE]      # one design, every objective and constraint
#   ssgmt design optimize [--config THIS_FILE]      # Pareto front + weighted-sum PSO vs Table 1

design:
  assumptions:
    rod_length_m: 0.100                 # l_m: fixed at 100 mm by the paper
    winding_axial_factor: 1.05          # eta_c1 (paper: "usually 1.05")
    winding_radial_factor: 1.15         # eta_c2 (paper: "usually 1.15")
    coil_gap_m: 0.0                     # r_ca1 = r_m + gap; the paper takes r_ca1 ~ r_m, which gives its
                                        #   3261 turns (a real bobbin and the sensing coil need ~0.3 mm)
    copper_resistivity_ohm_m: 1.72e-8   # rho_cw, as printed
    copper_density_kg_m3: 8960          # rho_c
    rod_density_kg_m3: 9250             # rho_m, Terfenol-D
    yoke_density_kg_m3: 8700            # rho_y, permalloy
    operating_current_a: 2.0            # I_c: peak of the sinusoidal drive current at which H_rod, the coil
                                        #   losses and the yoke loss are evaluated ("when the input current
                                        #   is constant"); the paper's large-signal tests go to 2 A
    operating_frequency_hz: 10.0        # f_c of that current: the paper's hysteresis tests run 0.5-10 Hz.
                                        #   (At 950 Hz it could not carry 2 A: ~100 mH with the rod is ~600 Ohm.)
    peak_current_a: 3.3                 # short-time current for "the coil field should reach 100 kA/m";
                                        #   3.3 A is the least with which the built design meets it
                                        #   (101.3 kA/m). Not the BP4610's +-60 V: that allows 2.7 A DC.
    max_current_density_a_per_mm2: 30   # the paper's "d_ca is limited by the maximum drive current":
                                        #   short-time density of the drive wire at peak_current_a
                                        #   (20-30 A/mm^2 is a usual figure for seconds)
    rod_relative_permeability: 8.0      # mu_m/mu0 of Terfenol-D in the circuit (5-10 in data sheets)
    yoke_relative_permeability: 5000    # mu_iron/mu0, permalloy end yokes; at this value the yokes'
                                        #   reluctance is < 0.1 % of the rod's, so H_rod barely sees t_y
    yoke_saturation_t: 1.5              # added constraint (not in the paper): the end yokes must carry the
                                        #   rod's flux at peak field; 50 % Ni permalloy saturates near 1.5 T
    yoke_resistivity_ohm_m: 0.1e-6      # rho_iron as printed (real permalloy: 0.45-0.6e-6)
    magnet_field_a_per_m: 21000         # H_p: effective magnetising force of the magnets, MMF = H_p l_p with
                                        #   l_p = l_ca (the magnets span the coil between the yokes). The
                                        #   paper's circuit has no magnet reluctance, so this is not the
                                        #   NdFeB coercivity (~900 kA/m) but the value that gives the built
                                        #   design ~22 kA/m of bias (the paper runs at 25 kA/m with a small
                                        #   static current on top)
    magnet_thickness_m: 0.003           # h_p ("t_p" in eq. 21), widens the end-yoke outline
    rod_saturation_magnetisation_a_per_m: 7.65e+5  # Ms: stroke and the yoke flux at peak field
    rod_anhysteretic_a_per_m: 17000     # a of M = Ms L(H/a)
    rod_saturation_strain: 1390.0e-6      # lambda_sat, strain = lambda_sat (M/Ms)^2: 95.8 um at 100 kA/m
                                        #   (the paper measures 95.6 um)
    rod_youngs_modulus_pa: 30.0e+9       # E^H for k_m = E A_m / l_m (data sheets: 18-55 GPa)
    disc_spring_stiffness_n_per_m: 1.0e+6  # k_disc, 1 N/um
    payload_mass_kg: 0.0                # added to eq. 17's m in f_m (output part, tool); the paper uses
                                        #   eq. 17's m alone. ~0.2 kg would be physical.
    sensing_wire_diameter_m: 0.1e-3     # d_cs; the sensing coil is one layer, r_cs2 = r_m + d_cs

  requirements:                         # the constraints of eq. 22 (section 3.2)
    min_coil_field_a_per_m: 100000      # short-time coil centre field at peak_current_a
    min_bias_field_a_per_m: 20000       # field of the magnets alone on the rod
    min_stroke_m: 100.0e-6              # output stroke at peak field (with the disc spring)

  bounds:                               # search box, mm: Table 1's ranges
    r_m_mm: [4, 8]
    r_ca2_mm: [8, 15]
    l_ca_mm: [100, 110]
    d_ca_mm: [0.25, 0.5]
    l_cs_mm: [18, 25]
    t_y_mm: [1.5, 3]

  objectives:
    sensing_turns: maximize             # eq. 22 maximises N_cs; the text after eq. 15 says keep it "as small
                                        #   as the design index allows". We follow eq. 22; `minimize` is the
                                        #   other reading (also: --sensing-turns on the command line).
    weights:                            # weighted sum J = sum w_i s_i (f_i / f_i(Table 1 selected) - 1) / sum w_i,
      h_rod_am: 1                       #   s_i = -1 for a maximised objective: J = 0 at the built design,
      n_cs: 1                           #   negative where a design is better on balance. The paper does not
      f_m_hz: 1                         #   say how it combined them; equal weights on relative change.
      w_ca_w: 1
      w_yl_w: 1
      m_kg: 1

  optimizer:                            # defaults of `ssgmt design optimize`
    seed: 1
    pareto_population: 126              # NSGA-III; 126 = Das-Dennis directions for 6 objectives, 4 partitions
    pareto_generations: 200
    pso_swarm: 40
    pso_iterations: 200
