"""Entry scripts that start and wire the stack (launch is not available), the topic tool standing in for the ros2 CLI, and benchmarks."""
