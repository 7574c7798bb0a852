"""What more than one method builds on, so that no method imports another's folder for it: the track-guided
policy network (configuration_track_policy.py, modeling_track_policy.py: ATM's network, BC as its tracks-zeroed
`bc_mode`, and the backbone VPT, R3M, Diffusion Policy and UniPi reuse) and ResNet-18's GroupNorm trunk
(resnet.py, for R3M and Diffusion Policy)."""
