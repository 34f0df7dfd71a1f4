# piezoctl: a config for hardware sessions (PCI-1716 -> E-505 -> P-517.3CD).
#
# On the real stage the controllers use the identified model, eq 4 (a1 = 1650),
# not Section 5's deliberately wrong a1 = 650 of configs/paper.yaml.  Better
# still, identify your own stage and merge in the large-signal gain:
#   piezoctl identify configs/hardware.yaml --device comedi:/dev/comedi0 --delay fit --out runs/id
#   piezoctl calibrate configs/hardware.yaml --device comedi:/dev/comedi0 --model runs/id/model.yaml --out runs/cal
# and point `model:` at runs/cal/model.yaml.  Every other section takes
# configs/paper.yaml's values (Table 1 gains, 90 µm sine, device defaults).

model: models/paper-eq4.yaml
