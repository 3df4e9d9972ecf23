name: tape_a
known: true
description: roll of packing tape held on its side; wound layers give concentric ridges
outline: {kind: ellipse, size_mm: [96, 96]}
visual: {kind: print, base: 170, contrast: 0.45, density: 0.6}
tactile: {kind: rings, amplitude_mm: 0.12, period_mm: 1.2, roughness_mm: 0.05}
