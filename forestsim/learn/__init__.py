"""Learning to fly it: the Gymnasium environment, the networks, PPO training, DAgger
imitation of the privileged expert, and ONNX export."""
