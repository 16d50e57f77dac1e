"""The Python servo the compiled one (core/src/servo_*.cpp) was ported from: the test oracle of its laws,
estimators, force control, modes, rules and sequence."""
