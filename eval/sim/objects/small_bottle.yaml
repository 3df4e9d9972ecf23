name: small_bottle
known: true
small: true
description: small medicine bottle with a printed label and a ribbed cap band
outline: {kind: rect, size_mm: [36, 56]}
visual: {kind: label, base: 230, contrast: 0.7, density: 2.0, label_fraction: 0.7}
tactile: {kind: ridges, amplitude_mm: 0.06, period_mm: 1.2, angle_deg: 90, roughness_mm: 0.02}
