"""Tools: version comparisons (results node by node, wall time A/B) and the test-sequence maker."""
