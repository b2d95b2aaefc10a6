"""De-identification of what Intus exports (DICOM-SEG): consistent pseudonyms, no identifiers.

A DICOM-SEG copies the Patient and Study modules of its source images (the standard asks for
it, so that the SEG joins the source study). :class:`Pseudonymizer` rewrites those modules
before the copy:

* ``PatientName`` and ``PatientID`` become a pseudonym ``ANON`` + 12 hex digits of an
  HMAC-SHA256 of the source patient ID (of name and birth date when the ID is empty) under a
  secret salt; ``AccessionNumber`` likewise (``A`` + 15 hex digits; empty stays empty). The same
  source identifiers give the same pseudonyms for one salt: within one run of Intus (the
  default salt, :func:`run_pseudonymizer`, is random per process) or across runs when the
  caller passes its own salt or sets ``$INTUS_DEIDENTIFY_SALT``. Without the salt a pseudonym cannot be traced back by hashing
  guessed IDs.
* ``PatientBirthDate``, ``ReferringPhysicianName``, ``StudyID`` are emptied (type 2: present,
  no value); every other attribute of the Patient, Patient Study, General Study and Clinical
  Trial modules is removed, except sex, age, size, weight and BMI. A missing ``PatientAge`` is
  computed from birth date and study date first.
* Kept on purpose: ``StudyInstanceUID``, ``StudyDate`` / ``StudyTime`` and the UIDs of the
  referenced source images, without which the SEG no longer points at its source series.
  ``PatientIdentityRemoved`` = ``YES`` and ``DeidentificationMethod`` say what was done.

Private tags are dropped from the copies. Only top-level attributes are rewritten (the
modules above have no identifying nested items that a SEG copies).
"""
from __future__ import annotations

import copy
import hashlib
import hmac
import os
import secrets
from typing import Any

#: attributes that stay (non-identifying facts the analysis needs)
KEPT = frozenset({"PatientSex", "PatientAge", "PatientSize", "PatientWeight", "PatientBodyMassIndex",
                  "StudyInstanceUID", "StudyDate", "StudyTime", "QualityControlSubject"})
#: type 2 attributes written empty
EMPTIED = ("PatientBirthDate", "ReferringPhysicianName", "StudyID")
#: the top-level attributes of the Patient, Patient Study, General Study, Clinical Trial Subject
#: and Clinical Trial Study modules (the ones a SEG copies from its source; DICOM 2024)
PATIENT_STUDY_ATTRIBUTES = frozenset("""
AccessionNumber AdditionalPatientHistory AdmissionID AdmittingDiagnosesCodeSequence
AdmittingDiagnosesDescription Allergies BreedRegistrationSequence
ClinicalTrialProtocolEthicsCommitteeApprovalNumber ClinicalTrialProtocolEthicsCommitteeName
ClinicalTrialProtocolID ClinicalTrialProtocolName ClinicalTrialSiteID ClinicalTrialSiteName
ClinicalTrialSponsorName ClinicalTrialSubjectID ClinicalTrialSubjectReadingID
ClinicalTrialTimePointDescription ClinicalTrialTimePointID ClinicalTrialTimePointTypeCodeSequence
ConsentForClinicalTrialUseSequence ConsultingPhysicianIdentificationSequence ConsultingPhysicianName
DeidentificationMethod DeidentificationMethodCodeSequence EthnicGroup EthnicGroupCodeSequence
GeneticModificationsSequence GroupOfPatientsIdentificationSequence IssuerOfAccessionNumberSequence
IssuerOfAdmissionIDSequence IssuerOfClinicalTrialProtocolID IssuerOfClinicalTrialSiteID
IssuerOfClinicalTrialSubjectID IssuerOfClinicalTrialSubjectReadingID IssuerOfClinicalTrialTimePointID
IssuerOfPatientID IssuerOfPatientIDQualifiersSequence IssuerOfServiceEpisodeIDSequence
LastMenstrualDate LongitudinalTemporalEventType LongitudinalTemporalOffsetFromEvent
MeasuredAPDimension MeasuredLateralDimension MedicalAlerts MedicalRecordLocator
NameOfPhysiciansReadingStudy Occupation OtherClinicalTrialProtocolIDsSequence OtherPatientIDs
OtherPatientIDsSequence OtherPatientNames PatientAddress PatientAge PatientAlternativeCalendar
PatientBirthDate PatientBirthDateInAlternativeCalendar PatientBirthName PatientBirthTime
PatientBodyMassIndex PatientBreedCodeSequence PatientBreedDescription PatientComments
PatientDeathDateInAlternativeCalendar PatientID PatientIdentityRemoved PatientMotherBirthName
PatientName PatientReligiousPreference PatientSex PatientSexNeutered PatientSize
PatientSizeCodeSequence PatientSpeciesCodeSequence PatientSpeciesDescription PatientState
PatientTelephoneNumbers PatientWeight PhysiciansOfRecord PhysiciansOfRecordIdentificationSequence
PhysiciansReadingStudyIdentificationSequence PregnancyStatus ProcedureCodeSequence
QualityControlSubject ReasonForPerformedProcedureCodeSequence ReasonForVisit
ReasonForVisitCodeSequence ReferencedPatientPhotoSequence ReferencedPatientSequence
ReferencedStudySequence ReferringPhysicianIdentificationSequence ReferringPhysicianName
RequestingService RequestingServiceCodeSequence ResponsibleOrganization ResponsiblePerson
ResponsiblePersonRole ServiceEpisodeDescription ServiceEpisodeID SmokingStatus
SourcePatientGroupIdentificationSequence StrainAdditionalInformation StrainCodeSequence
StrainDescription StrainNomenclature StrainStockSequence StudyDate StudyDescription StudyID
StudyInstanceUID StudyTime TypeOfPatientID
""".split())
#: DeidentificationMethod (LO, at most 64 characters)
METHOD = "Intus: salted-hash pseudonyms, birth date removed, UIDs kept"
_PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")


def _age_string(birth: str, on: str) -> str | None:
    """DICOM Age String (``034Y``) between two DA dates (YYYYMMDD), or None."""
    try:
        b = (int(birth[:4]), int(birth[4:6]), int(birth[6:8]))
        d = (int(on[:4]), int(on[4:6]), int(on[6:8]))
    except (ValueError, IndexError):
        return None
    years = d[0] - b[0] - (1 if d[1:] < b[1:] else 0)
    return f"{years:03d}Y" if 0 <= years <= 999 else None


class Pseudonymizer:
    """Consistent pseudonyms under one secret ``salt`` (bytes; random when not given)."""

    def __init__(self, salt: bytes | None = None) -> None:
        self._salt = bytes(salt) if salt is not None else secrets.token_bytes(32)

    def _digest(self, kind: str, value: str) -> str:
        return hmac.new(self._salt, f"{kind}:{value}".encode("utf-8"), hashlib.sha256).hexdigest().upper()

    def patient_pseudonym(self, patient_id: str, name: str = "", birth_date: str = "") -> str:
        """``ANON`` + 12 hex digits for a source patient (its ID, else its name and birth date)."""
        key = patient_id.strip() or f"{name.strip()}|{birth_date.strip()}"
        return "ANON" + self._digest("patient", key)[:12]

    def accession_pseudonym(self, accession: str) -> str:
        """``A`` + 15 hex digits (16 characters, the SH limit); empty for an empty number."""
        accession = accession.strip()
        return "A" + self._digest("accession", accession)[:15] if accession else ""

    def apply(self, ds: Any) -> Any:
        """Rewrite the Patient and Study attributes of pydicom dataset ``ds`` in place; returns it."""
        pid = str(getattr(ds, "PatientID", "") or "")
        name = str(getattr(ds, "PatientName", "") or "")
        birth = str(getattr(ds, "PatientBirthDate", "") or "")
        accession = str(getattr(ds, "AccessionNumber", "") or "")
        if not str(getattr(ds, "PatientAge", "") or "") and birth:
            age = _age_string(birth, str(getattr(ds, "StudyDate", "") or ""))
            if age:
                ds.PatientAge = age
        for kw in PATIENT_STUDY_ATTRIBUTES - KEPT:
            if kw in ds:
                delattr(ds, kw)
        ds.remove_private_tags()
        pseudonym = self.patient_pseudonym(pid, name, birth)
        ds.PatientName = pseudonym
        ds.PatientID = pseudonym
        ds.AccessionNumber = self.accession_pseudonym(accession)
        for kw in EMPTIED:
            setattr(ds, kw, "")
        ds.PatientIdentityRemoved = "YES"
        ds.DeidentificationMethod = METHOD
        return ds

    def deidentified_copy(self, ds: Any) -> Any:
        """A de-identified deep copy of ``ds`` without its pixel data (``ds`` is untouched)."""
        from pydicom.dataset import Dataset

        out = Dataset()
        for elem in ds:
            if elem.keyword not in _PIXEL_KEYWORDS:
                out.add(copy.deepcopy(elem))
        if getattr(ds, "file_meta", None) is not None:
            out.file_meta = copy.deepcopy(ds.file_meta)
        return self.apply(out)


_RUN: Pseudonymizer | None = None


#: environment variable with a site secret: the same pseudonyms in every run that sets it
SALT_ENV = "INTUS_DEIDENTIFY_SALT"


def run_pseudonymizer() -> Pseudonymizer:
    """The pseudonymizer of this run: salted with ``$INTUS_DEIDENTIFY_SALT`` when set (the
    same pseudonyms across runs, e.g. one ``intus segment`` call per series),
    else with one random salt per process."""
    global _RUN
    secret = os.environ.get(SALT_ENV, "")
    if secret:
        return Pseudonymizer(secret.encode("utf-8"))
    if _RUN is None:
        _RUN = Pseudonymizer()
    return _RUN


__all__ = ("Pseudonymizer", "run_pseudonymizer", "KEPT", "EMPTIED", "PATIENT_STUDY_ATTRIBUTES", "METHOD",
           "SALT_ENV")
