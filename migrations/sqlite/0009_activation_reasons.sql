-- Why a version was activated (issue 13), kept with the activation beside
-- who did it. Empty for activations recorded before this migration and for
-- those made by resolving a recalibration request (its resolution says why).
-- Never edit once shipped.
ALTER TABLE calibration_activations ADD COLUMN reason TEXT NOT NULL DEFAULT '';
