-- Why a version was activated (issue 13), kept with the activation beside
-- who did it: the twin of SQLite's 0009_activation_reasons.sql. Empty for
-- activations made by resolving a recalibration request (its resolution says
-- why). Never edit once shipped.
ALTER TABLE calibration_activations ADD COLUMN reason TEXT NOT NULL DEFAULT '';
