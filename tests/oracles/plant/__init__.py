"""The Python emulator the compiled one (core/src/plant*.cpp, drive.cpp) was ported from: the test
oracle of every rule it keeps (tests/test_plant_core.py runs both on the same frames)."""
