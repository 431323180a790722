# The theory of occlusion-coded light transport (the paper's Sec. 2 and Fig. 1): a convex
# Lambertian sphere, double-pinhole camera units, a planar coded occluder and a complex
# self-occluding shape, all lit by the same distant sky (HEALPix nside 4, 192 directions).
name: sculpture
kind: sculpture
# Each level is 8 independent noise draws (their mean and its standard error): one draw
# of the 20 dB pinhole scatters by 2 dB.
noise: {psnr_db: [20, 40, 60, 80], seed: 1, realizations: 8}
sculpture:
  grid: {kind: healpix, nside: 4}
  albedo: 0.5
  scenes: [sphere, pinhole, coded, complex]
  noise_reference: sphere   # one absolute noise level for every scene: light gathering counts
  priors: [gaussian, sparse]
output: {figures: true}
