# The `dose` profile: the default run plus the dose-response experiment (params `dose`, REPORT.md
# "Dose-response: can the pipeline see P-V?"): `make repro PROFILE=dose`.  The default run's stages
# are not re-run when their outputs exist (their params are the default profile's).
dose.gains: [0.0, 1.0, 2.0]
dose.train.seeds: [0, 1, 2, 3, 4]   # 5 seeds per dose run (fixed before this measurement: one Joint-beta-cVAE seed in
                                    #   three failed at gain 2), every seed in the means; failed seeds counted in the report
