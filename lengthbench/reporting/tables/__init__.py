"""The paper's tables from run records: kinds (``kinds``), the cell model (``model``), rendering
to md/tex/csv (``render``), the published reference numbers (``reference``) and efficiency."""
