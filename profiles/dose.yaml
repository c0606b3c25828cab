# The `dose` profile: the default run plus the dose-response experiment (params `dose`, REPORT.md
# "Dose-response: can the pipeline see P-V?"): `make repro PROFILE=dose`.  The default run's stages
# are not re-run when their outputs exist (their params are the default profile's).
dose.gains: [0.0, 1.0, 2.0]
