# no callbacks: no checkpoints are written (test_after_fit then tests the final weights)
{}
