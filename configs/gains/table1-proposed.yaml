# Gain set of the proposed controller, Table 1 of the paper (eq 17-23, 34-35).
# Refer to it from a config with:   gains: {proposed: gains/table1-proposed.yaml}
controller: proposed        # optional; must match the key it is referred from
lambda: 90                  # λ, feedback gain on the filtered error r, 1/s
alpha: 4130                 # α, filter gain of r = δe + α e (eq 14), 1/s
k1: 530                     # observer gain (eq 22-23), 1/s
kp: 6000                    # learning gain (eq 34), continuous-time
kq: 19                      # learning output gain (eq 17/21), dimensionless
rho: 1.0e5                  # saturation level ρ of f̂ (eq 35), sensor V/s
learning_law: continuous    # continuous: f̂ -= kp ΔT r;  literal: f̂ -= kp r (as printed)
